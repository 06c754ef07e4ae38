"""core: what every stage shares, and nothing a stage owns.

Modules, the maths first: ``sphere`` (directions, solid angles, lat-long images), ``frame`` (the
orthonormal frame about a normal), ``basis`` (the light basis), ``camera``, ``mesh``,
``raytrace`` (Embree), ``brdf_jit`` and ``brdf`` (the Torrance-Sparrow terms, numba and numpy),
``skin`` (the diffuse model, eqs. 6-7), ``colour`` (OpenColorIO; ``display_fast``, its display
transform as a guarded table), ``imageio`` (OpenImageIO),
``writer`` (every output written aside and swapped in), ``provenance``, ``errors``, ``log``,
``metrics``, ``pictures``.

Common rules, here and in every package above:

- Frames: the stage frame is right-handed, +Y up, the subject facing +Z; transforms are named for
  the frames they map between (``world_from_camera``); directions point away from the surface
  (toward the light, toward the camera) and are unit length along the last axis.
- Units: metres; radians inside the code (degrees only at the command line); radiance under
  unit irradiance from each light (the capture spec's radiometric convention), scene-linear.
- Shapes: arrays broadcast over leading axes, the last one being ``3`` (a vector, an RGB
  value) or ``n`` (the lights, in the basis' index order); images are ``(H, W, ...)``.
- What may fail: bad input raises a :class:`~lightstage.core.errors.LightstageError` subclass
  naming the file and the problem (the command line exits 2 on it); anything else is a bug.
  core imports nothing from the other packages.
"""
