"""render: the asset from new viewpoints and under new light (the paper's sections 4.3-4.4), as
a Hydra render delegate would draw a USD stage.

Modules, in data order: ``usdcamera`` (UsdGeomCamera <-> OpenCV pinhole), ``usdlights`` (UsdLux
lights as light maps), ``scene`` (a stage as render items), ``viewsynth`` (reflectance functions
for a new view, eq. 9, numpy), ``shading`` (the same as operators on the lighting, numba),
``renderer`` (items to images), ``job`` and ``relight_job`` (``lightstage render`` and
``relight`` as libraries).

Rules: images are scene-linear ``(H, W, 3)`` float32 until a display transform; a source view
is reproduced exactly (eq. 4), other views by eq. 9; outputs are written through
:mod:`lightstage.core.writer`. The most downstream package: it may import any other but
``simulate`` and ``plan``.
"""
