"""The bake as the inverse of the renderer's lookup: iterative back-projection.

Baking resamples a camera's pixels at the texels' projections (``A``: texels <- pixels,
mask-aware bilinear taps, :func:`lightstage.texture.space.bilinear_taps`), and rendering at
that camera resamples the texels at each pixel's surface point (``B``: pixels <- texels, the
renderer's bilinear texel footprint). At about one texel per pixel the round trip ``B A`` is
a blur of two tents, which costs several dB under sharp lighting (a sun's shadow edges and
highlights). The bake therefore solves for texel values whose rendering reproduces the
camera's own image, by iterative back-projection (Irani and Peleg 1991), started from the
plain resampling:

    T_0     = A I
    T_{k+1} = T_k + beta A D (I - B T_k)          (D: the pixels B reaches on the subject)

Every step is linear in the image ``I``, so the bake stays one sparse operator applied to the
pixels' reflectance functions, ``T = M I`` (:meth:`BackProjection.operator`), with

    M_0 = A,   M_{k+1} = M_k + beta A D (E - B M_k)

(``E`` the identity on pixels). ``M`` depends on geometry alone, never on the lighting, so
relighting the baked texels stays the field's linear relighting (eq. 4) and every function a
layer holds is a fixed combination of the camera's own observations. Where several texels fall
in one pixel (grazing surfaces), ``A D`` spreads the pixel's residual over them in the
proportions ``A`` gives; where a pixel has no texel of the camera (``D = 0``), nothing changes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse

from lightstage.core.camera import Camera
from lightstage.core.mesh import Mesh
from lightstage.core.raytrace import Tracer
from lightstage.texture.space import texel_taps

#: back-projection steps (each about squares the remaining blur's error at mid frequencies;
#: one step already keeps the operator at ~5x the plain taps)
STEPS = 2
#: the step size beta (1: the plain Irani-Peleg update)
STEP_SIZE = 1.0


def texel_footprint(mesh: Mesh, camera: Camera, shape: tuple[int, int], tracer: Tracer,
                    mask: np.ndarray | None = None) -> scipy.sparse.csr_matrix:
    """``B``: each pixel of ``camera`` as the bilinear blend of the texels (of a texture of
    ``shape (Ht, Wt)`` over ``mesh``'s UVs) at its ray's first hit, exactly as the renderer
    looks texels up: ``(H W, Ht Wt)`` sparse, rows of pixels off ``mask`` or missing the mesh
    empty. Rows are not normalised (see :meth:`BackProjection.build`)."""
    H, W = camera.height, camera.width
    Ht, Wt = shape
    origins, directions = camera.rays()
    hits = tracer.intersect(origins, directions)
    seen = hits.valid if mask is None else hits.valid & np.asarray(mask, bool)
    pixels = np.flatnonzero(seen.ravel())
    uv = mesh.interpolate(mesh.uvs, hits.prim.ravel()[pixels], hits.u.ravel()[pixels],
                          hits.v.ravel()[pixels])
    taps = texel_taps(uv, None, Wt, Ht)
    return scipy.sparse.csr_matrix((taps.weights.ravel(),
                                    (np.repeat(pixels, 4), (taps.rows * Wt + taps.cols).ravel())),
                                   shape=(H * W, Ht * Wt))


@dataclass
class BackProjection:
    """The back-projected bake operator of one camera.

    A:  ``(Ht Wt, H W)`` the plain resampling of every texel the camera's layer holds (rows
        of other texels empty), each row summing to 1
    B:  ``(H W, Ht Wt)`` the renderer's lookup (:func:`texel_footprint`), restricted to the
        texels the layer holds and renormalised over them, as the renderer does; rows of
        pixels that reach none of them empty (``D = 0`` there)
    """

    A: scipy.sparse.csr_matrix
    B: scipy.sparse.csr_matrix
    steps: int = STEPS
    beta: float = STEP_SIZE

    @classmethod
    def build(cls, A: scipy.sparse.csr_matrix, footprint: scipy.sparse.csr_matrix,
              held: np.ndarray, steps: int = STEPS, beta: float = STEP_SIZE):
        """From the layer's plain resampling ``A``, the camera's texel ``footprint`` and
        ``held (Ht Wt,)`` bool, the texels the layer holds."""
        keep = scipy.sparse.diags(held.astype(np.float64))
        B = (footprint @ keep).tocsr()
        total = np.asarray(B.sum(axis=1)).ravel()
        B = (scipy.sparse.diags(np.where(total > 0, 1.0 / np.maximum(total, 1e-30), 0.0))
             @ B).tocsr()
        B.eliminate_zeros()
        return cls(A.tocsr(), B, steps, beta)

    def operator(self, texels: np.ndarray, steps: int | None = None) -> scipy.sparse.csr_matrix:
        """``M_k`` (``k = steps``, default :attr:`steps`) on the rows of ``texels`` (flat
        texel indices): ``(m, H W)``. Step ``k`` needs ``M_{k-1}`` on the texels ``B``
        reaches from the pixels the rows touch (about two texels further each way), so a
        tile's operator is built from its own texels and a thin halo, never the texture."""
        steps = self.steps if steps is None else steps
        if steps <= 0:
            return self.A[texels]
        AD_t = self._AD[texels]
        BM = (AD_t @ self.B).tocsc()                                     # (m, Ht Wt)
        reach = np.flatnonzero(np.diff(BM.indptr) > 0)
        previous = self.operator(np.asarray(texels), steps - 1)
        # M_k = M_{k-1} + beta A D (E - B M_{k-1})
        out = (previous + self.beta * (AD_t - BM[:, reach] @ self.operator(reach, steps - 1)))
        out = out.tocsr()
        out.eliminate_zeros()
        return out

    @property
    def _AD(self) -> scipy.sparse.csr_matrix:
        """``A D``: the resampling's taps on the pixels the lookup reaches (``D``)."""
        if not hasattr(self, "_ad"):
            D = scipy.sparse.diags((np.diff(self.B.indptr) > 0).astype(np.float64))
            self._ad = (self.A @ D).tocsr()
        return self._ad
