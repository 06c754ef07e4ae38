"""Publishing and validating a USD asset: the shipped head at 512 x 512 texels, the paper's
64 x 32 lights, k = 8 PCA coefficients per component in 128-texel tiles, packed shadow maps
(synthetic data of the real sizes)."""

from __future__ import annotations

import shutil

import numpy as np

from .common import timed


def asset_data(size: int = 512, k: int = 8, tile: int = 128):
    from lightstage.core import mesh as meshio
    from lightstage.asset.names import pack_shadow_bits
    from lightstage.asset.write import AssetData, BasesData
    from lightstage.core.basis import LightBasis
    from lightstage.simulate.scene import default_mesh_path, placement
    from lightstage.texture.tangents import tangent_frames
    path = default_mesh_path()
    raw = meshio.load(path)
    head = raw.transformed(placement(path, raw))
    basis = LightBasis.from_grid(64, 32)
    n = len(basis)
    rng = np.random.default_rng(0)
    _, _, normals, covered = tangent_frames(head, size, size)
    tiles = (-(-size // tile)) ** 2
    f32 = np.float32
    return AssetData(
        mesh=head, texel_resolution=(size, size), basis=basis,
        maps={"normal": normals, "albedo": np.full((size, size, 3), 0.5, f32),
              "coverage": covered.astype(f32), "roughness": np.full((size, size), 0.3, f32),
              "specular_energy": np.full((size, size), 0.05, f32)},
        diffuse_coefficients=rng.normal(size=(size, size, k)).astype(f32),
        diffuse_bases=BasesData(rng.normal(size=(tiles, k, n, 3)).astype(f32),
                                mean=rng.normal(size=(tiles, n, 3)).astype(f32)),
        specular_coefficients=rng.normal(size=(size, size, k)).astype(f32),
        specular_bases=rng.normal(size=(tiles, k, n, 1)).astype(f32),
        specular_view_directions=normals.astype(f32),
        shadow_maps=pack_shadow_bits(rng.random((size, size, n), dtype=f32) > 0.3),
        compression="pca", k=k, tile_size=tile)


def run(work, report):
    from lightstage.asset.read import open_asset_view
    from lightstage.asset.validate import validate
    from lightstage.asset.write import write_asset
    data = asset_data()
    out = work / "usd" / "head.usd"
    shutil.rmtree(out.parent, ignore_errors=True)
    seconds, root = timed(write_asset, out, data)
    size = sum(p.stat().st_size for p in out.parent.rglob("*") if p.is_file())
    report.add("publish head asset 512x512 texels, 2048 lights, k=8 (incl. validation)",
               seconds, "s")
    report.add("  asset size on disk", size / 2**20, "MiB")
    seconds, findings = timed(validate, root)
    report.add("validate the asset (USD rules + schema checks)", seconds, "s")
    seconds, _ = timed(open_asset_view, root, repeat=3)
    report.add("open_asset_view (metadata and paths)", seconds, "s")
    shutil.rmtree(out.parent, ignore_errors=True)
