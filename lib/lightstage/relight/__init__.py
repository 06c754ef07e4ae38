"""relight: a field seen from its own cameras under new light (the paper's section 3).

Modules: ``environment`` (lat-long environments projected onto the light basis),
``weighted_sum`` (eq. 4: the relit image as a weighted sum of the field's images),
``lighting`` (what eq. 4 applies to and what it applies), ``local_light`` (different light on
different pixels, 3.4), ``clothing`` (a new colour for the clothing, 3.4), ``matte``
(environment matting, the appendix).

Rules: a light map ``Lbar (n, 3)`` is the mean radiance over each light's cell, so eq. 4's
weights are ``Lbar dOmega``; relighting streams the field tile by tile; an unusable
environment raises :class:`~lightstage.core.errors.EnvironmentMapError`. Imports core, capture
and field.
"""
