"""lightstage: relightable, publishable assets from light-stage captures of a face.

An implementation of Debevec et al., "Acquiring the Reflectance Field of a Human Face",
SIGGRAPH 2000. The data's way through the package, upstream first:

    capture (manifest, frames)  ->  field (reflectance functions)  ->  analysis
    (shadow, separation, fits)  ->  texture space  ->  compression  ->  USD asset
    ->  render / view

``lightstage.simulate`` is a virtual light stage that writes captures with ground truth.
"""

__version__ = "0.1.0"
