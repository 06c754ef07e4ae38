"""analysis: skin reflectance from reflectance functions (paper sections 4.1-4.4).

Modules, one paper step each, in data order: ``shadow`` (the shadow map), ``separation``
(specular and diffuse parts by colour-space separation), ``lobe`` (the surface normal and
diffuse albedo from a Lambertian lobe), ``ramp`` (the diffuse chromaticity ramp of eqs. 6-7),
``specular`` (specular energy, specular normal, an approximate roughness); then ``kernels``
(their per-sample loops compiled with numba, held equal to the numpy steps by the tests),
``functions`` (:func:`analyze_functions` on a batch of functions), ``tile``
(:func:`analyze_tile` on a field tile's masked pixels), ``field_analysis`` (a whole field, its
maps written into it), ``export`` (the maps as images).

Rules: a batch is ``R (P, m, 3)`` over the ``m`` valid lights, directions ``(m, 3)`` in the
stage frame; results are per-function arrays ``(P, ...)``, and a function the analysis cannot
fit gets a method code saying so (``METHOD_UNLIT``, ...), not an exception. Imports core and
field only.
"""

from lightstage.analysis.functions import (
    METHOD_COLOUR, METHOD_GREY, METHOD_NAMES, METHOD_UNLIT, AnalysisOptions, AnalysisResult,
    analyze_functions, light_chromaticity,
)
from lightstage.analysis.tile import MAPS, analyze_tile

__all__ = ["analyze_functions", "analyze_tile", "AnalysisOptions", "AnalysisResult", "MAPS",
           "METHOD_COLOUR", "METHOD_GREY", "METHOD_UNLIT", "METHOD_NAMES",
           "light_chromaticity"]
