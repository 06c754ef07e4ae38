"""texture: reflectance functions moved from the cameras' pixels onto the face's texels
(the paper's section 4.5), and compressed.

Modules, in data order: ``tangents`` (which triangle covers each texel, and its tangent frame),
``space`` (the surface point under each texel and how each camera sees it), ``bake`` (each
camera's functions resampled into texels), ``compress`` (PCA or DCT codecs that relight straight
from their coefficients; the shadow map's bit packing).

Rules: a texel image is ``(H, W, ...)`` over the UV layout, texel ``(row, column)`` centred at
``uv = ((column + 0.5) / W, 1 - (row + 0.5) / H)`` (row 0 at the top, as UsdUVTexture reads
it); tangent-space normals are ``(n . T, n . B, n . N)``; a texel outside the UV layout is
empty (weight 0), never an error. Imports core, field, relight and analysis at most.
"""
