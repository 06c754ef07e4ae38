"""lightstage: relightable, publishable assets from light-stage captures of a face.

An implementation of Debevec et al., "Acquiring the Reflectance Field of a Human Face",
SIGGRAPH 2000. The stage packages, in the data's order (each imports only from those above it):

    core      what every stage shares: sphere, frame, basis, camera, mesh, raytrace, brdf,
              skin, colour, imageio, writer, errors, log
    capture   a light stage's recording: manifest, response curves, light calibration
    field     reflectance functions on disk: decode, artifacts, ingest, polarised passes, store
    relight   the field under new light from its own cameras (eq. 4), clothing, mattes
    analysis  shadow, separation, lobe, ramp, specular: the skin's reflectance (4.1-4.4)
    texture   texture space, tangents, the bake, compression (4.5)
    asset     the USD asset: names, layout, write, read, validate, publish
    render    new views under new light (4.3-4.4), as a Hydra delegate would

``lightstage.plan`` describes the steps from a capture to an asset once, for both executors
(in-process and the Dask pipeline); ``lightstage.simulate`` is a virtual light stage that writes
captures with ground truth (it uses core and capture only). Each package's docstring states its
modules and its rules; ``lightstage.core``'s states the rules they all share (frames, units,
shapes, errors).
"""

__version__ = "0.1.0"

import os as _os

# Idle threads sleep instead of spinning (unless the user says otherwise): the hot paths hand
# work between numba's OpenMP pool, OpenBLAS and OpenColorIO on a few cores, and a pool that
# busy-waits after its parallel region takes the cores from the next one (on 2 cores the
# viewer's display transform ran 1.7x slower after a render). Effective when lightstage is
# imported before numpy, as the ``lightstage`` command does.
for _name, _value in (("OMP_WAIT_POLICY", "PASSIVE"), ("OPENBLAS_THREAD_TIMEOUT", "4")):
    _os.environ.setdefault(_name, _value)
del _name, _value
