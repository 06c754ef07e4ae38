"""Skin reflectance analysis of reflectance functions (paper sections 4.1-4.4).

From each pixel's reflectance function: the shadow map (:mod:`.shadow`), the specular and
diffuse parts by colour-space separation (:mod:`.separation`), the surface normal and diffuse
albedo from a Lambertian lobe (:mod:`.lobe`), the diffuse chromaticity ramp of eqs. 6-7
(:mod:`.ramp`), and the specular energy, specular normal and an approximate roughness
(:mod:`.specular`). :func:`analyze_functions` runs them on a batch of functions
(:mod:`.functions`), :func:`analyze_tile` on the masked pixels of a field tile (:mod:`.tile`).
"""

from lightstage.analysis.functions import (
    METHOD_COLOUR, METHOD_GREY, METHOD_NAMES, METHOD_UNLIT, AnalysisOptions, AnalysisResult,
    analyze_functions, light_chromaticity,
)
from lightstage.analysis.tile import MAPS, analyze_tile

__all__ = ["analyze_functions", "analyze_tile", "AnalysisOptions", "AnalysisResult", "MAPS",
           "METHOD_COLOUR", "METHOD_GREY", "METHOD_UNLIT", "METHOD_NAMES",
           "light_chromaticity"]
