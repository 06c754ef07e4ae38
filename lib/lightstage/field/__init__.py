"""field: reflectance fields, every pixel's reflectance function ``R(theta, phi)`` on disk
(the paper's section 3.2).

Modules, in data order: ``decode`` (one light's frame from a capture's files, in the field's
units), ``artifacts`` (lights a flare or the phi bar made unusable), ``ingest`` (a capture into
a field), ``polarized`` (the cross- and parallel-polarised passes separated, fig. 9),
``store`` (the Zarr store: :class:`~lightstage.field.store.ReflectanceField`).

Rules: a field is float32 ``(H, W, n_lights, 3)`` per camera, read tile by tile, as if lit by
white light (the light colour divided out), in the camera's scene-linear colour space; fields
are written aside and swapped in whole; a missing, incomplete or foreign field raises
:class:`~lightstage.core.errors.FieldError`. Imports core and capture.
"""
