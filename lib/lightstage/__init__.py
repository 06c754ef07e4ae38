"""lightstage: relightable, publishable assets from light-stage captures of a face.

An implementation of Debevec et al., "Acquiring the Reflectance Field of a Human Face",
SIGGRAPH 2000. The data's way through the package, upstream first:

    capture (manifest, frames)  ->  field (reflectance functions)  ->  analysis
    (shadow, separation, fits)  ->  texture space  ->  compression  ->  USD asset
    ->  render / view

``lightstage.simulate`` is a virtual light stage that writes captures with ground truth.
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
