"""Texture space and the bake (lightstage.texture.space, lightstage.texture.bake), against analytic answers:
UV spheres and a flat quad, fields that are linear in the image, an occluder whose shadow on
the view is computed by hand, and the simulated capture within its interpolation error."""

from __future__ import annotations

import numpy as np
import pytest

from lightstage.texture import space as texture
from lightstage.texture.bake import WHITE, Baker, PixelGather
from lightstage.core.basis import LightBasis
from lightstage.core.camera import Camera
from lightstage.field.store import ReflectanceField
from lightstage.plan import ingest
from lightstage.core.mesh import Mesh
from lightstage.texture.tangents import texel_uvs
from lightstage.core.metrics import psnr
from lightstage.core.raytrace import Tracer
from lightstage.relight.weighted_sum import relight_functions

GRID = (8, 4)


def uv_sphere(radius=0.1, centre=(0.0, 0.0, 0.0), rings=48, segments=96, u_range=(0.0, 1.0)):
    """A UV sphere: u = azimuth from +Z toward +X over ``u_range``, v = 1 at +Y."""
    phi = np.linspace(0.0, np.pi, rings + 1)
    theta = np.linspace(-np.pi, np.pi, segments + 1)
    pp, tt = np.meshgrid(phi, theta, indexing="ij")
    n = np.stack([np.sin(pp) * np.sin(tt), np.cos(pp), np.sin(pp) * np.cos(tt)], -1).reshape(-1, 3)
    u0, u1 = u_range
    uv = np.stack([u0 + (u1 - u0) * (0.5 + tt / (2 * np.pi)), 1.0 - pp / np.pi], -1).reshape(-1, 2)
    idx = np.arange((rings + 1) * (segments + 1)).reshape(rings + 1, segments + 1)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, c, d], 1), np.stack([a, d, b], 1)])
    return Mesh(np.asarray(centre) + radius * n, faces, uv, n, "sphere")


def combine(*meshes):
    offset, v, f, uv, nn = 0, [], [], [], []
    for m in meshes:
        v.append(m.vertices), f.append(m.faces + offset), uv.append(m.uvs), nn.append(m.normals)
        offset += len(m.vertices)
    return Mesh(np.concatenate(v), np.concatenate(f), np.concatenate(uv), np.concatenate(nn))


def sphere_uv_direction(uv, u_range=(0.0, 1.0)):
    u0, u1 = u_range
    theta = ((uv[..., 0] - u0) / (u1 - u0) - 0.5) * 2 * np.pi
    phi = (1.0 - uv[..., 1]) * np.pi
    return np.stack([np.sin(phi) * np.sin(theta), np.cos(phi), np.sin(phi) * np.cos(theta)], -1)


def test_texels_are_the_surface_points_under_their_uvs():
    mesh = uv_sphere()
    g = texture.texel_geometry(mesh, 128, 64)
    assert g.valid.all()                                    # the UV layout covers the square
    uv = texel_uvs(128, 64)
    d = sphere_uv_direction(uv)
    # on the faceted sphere: within its chordal error of the analytic point
    assert np.abs(g.points - 0.1 * d).max() < 0.1 * 3e-3
    assert np.degrees(np.arccos(np.clip(np.sum(g.normals * d, -1), -1, 1))).max() < 0.5
    half = texture.texel_geometry(uv_sphere(u_range=(0.0, 0.5)), 128, 64)
    assert half.valid[:, :64].all() and not half.valid[:, 64:].any()   # empty texels


def test_bilinear_taps_are_exact_for_linear_images_and_skip_the_background(
        rng=np.random.default_rng(0)):
    H, W = 20, 30
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    image = (0.3 * xx - 0.7 * yy + 2.0)[..., None]
    u, v = rng.uniform(0, W - 1, 200), rng.uniform(0, H - 1, 200)
    taps = texture.bilinear_taps(u, v, None, (H, W))
    assert np.allclose(taps.sample(image)[:, 0], 0.3 * u - 0.7 * v + 2.0)
    mask = xx < 15
    taps = texture.bilinear_taps(u, v, mask, (H, W))
    assert np.allclose(taps.weights.sum(1)[taps.coverage > 0], 1.0)
    assert np.all(taps.weights[~mask[taps.rows, taps.cols]] == 0)
    inside = u < 14
    assert np.allclose(taps.coverage[inside], 1.0)


def test_default_resolution_is_one_texel_per_pixel_on_a_flat_quad():
    # a 0.2 m square facing an orthographic camera of 700 px/m: 140 px per UV unit
    s = 0.2
    quad = Mesh([[-s / 2, -s / 2, 0], [s / 2, -s / 2, 0], [s / 2, s / 2, 0], [-s / 2, s / 2, 0]],
                [[0, 1, 2], [0, 2, 3]], [[0, 0], [1, 0], [1, 1], [0, 1]])
    cam = Camera("ortho", 200, 200, [[700, 0, 99.5], [0, 700, 99.5], [0, 0, 1]],
                 Camera.look_at("c", (0, 0, 2), (0, 0, 0), 200, 200, 100).camera_from_world,
                 projection="orthographic")
    assert texture.texel_density(quad, cam) == pytest.approx(140.0, rel=1e-6)
    assert texture.default_resolution(quad, [cam], [None]) == 160      # rounded up to 32s


def test_a_camera_sees_what_is_in_front_and_weighs_it_by_foreshortening():
    """Sphere A at the origin, a small sphere B between it and the camera: the texels of A
    whose line of sight to the camera passes through B are hidden (computed by hand)."""
    a = uv_sphere(0.1, u_range=(0.0, 0.5))
    b = uv_sphere(0.03, centre=(0.02, 0.0, 0.25), rings=24, segments=48, u_range=(0.5, 1.0))
    mesh = combine(a, b)
    cam = Camera.look_at("front", (0.0, 0.0, 2.0), (0.0, 0.0, 0.0), 160, 160, 1600.0)
    g = texture.texel_geometry(mesh, 256, 128)
    o, d = cam.rays()
    mask = Tracer([mesh]).intersect(o, d).valid
    view = texture.texel_view(g, cam, mask, Tracer([mesh]))
    rows, cols = np.nonzero(g.valid[:, :128])                  # sphere A's texels
    p = g.points[rows, cols]
    n = g.normals[rows, cols]
    to_cam = cam.centre - p
    dist = np.linalg.norm(to_cam, axis=1)
    dirs = to_cam / dist[:, None]
    cos = np.sum(n * dirs, 1)
    # ray-sphere test against B (centre c, radius r) along the segment to the camera
    c, r = np.array([0.02, 0.0, 0.25]), 0.03
    oc = p - c
    bq = np.sum(oc * dirs, 1)
    miss = np.sqrt(np.maximum(np.sum(oc * oc, 1) - bq ** 2, 0))  # ray's distance from c
    ahead = bq < 0                                               # B lies toward the camera
    # B is faceted (its chords cut up to 4e-4 m inside the sphere): a margin either side
    hidden = ahead & (miss < r - 1e-3)
    clear = ~(ahead & (miss < r + 1e-3))
    vis = view.visible[rows, cols]
    assert hidden.sum() > 50
    assert not vis[hidden].any()
    front = (cos > 0.3) & clear
    assert vis[front].mean() > 0.99
    assert not vis[cos < 0].any()
    w = view.weight[rows, cols]
    assert np.all(w <= np.clip(cos, 0, 1) + 1e-6) and np.all(w[~vis] == 0)
    # away from the silhouette (feather = 1) and from grazing (smoothstep = 1): w = n . v
    u, v, _ = cam.project(p)
    centre_dist = np.hypot(u - 79.5, v - 79.5)
    inner = front & (centre_dist < 0.6 * 1600 * 0.1 / 2.0)
    assert inner.sum() > 100
    assert np.allclose(w[inner], cos[inner], atol=1e-4)
    assert np.allclose(view.view_directions[rows, cols][vis], dirs[vis], atol=1e-9)


# -- the bake ------------------------------------------------------------------------------------
def make_field(path, basis, cameras, masks, functions, mesh, maps=None):
    """A reflectance field written directly: ``functions[cam] (H, W, n, 3)``."""
    field = ReflectanceField.create(path, basis, tile=16)
    for cam in cameras:
        field.add_camera(cam, color_space="Linear Rec.709 (sRGB)")
        for t in field.tiles(cam.name):
            field.write_tile(cam.name, t, functions[cam.name][t.y0:t.y1, t.x0:t.x1])
            field.write_mask(cam.name, t, masks[cam.name][t.y0:t.y1, t.x0:t.x1])
        for key, (value, dtype) in (maps or {}).get(cam.name, {}).items():
            field.create_map(cam.name, key, value.shape[2:], dtype=dtype)
            field.write_map(cam.name, key, None, value)
    obj = path.parent / f"{path.name}_mesh.obj"
    mesh.write_obj(obj)
    field.set_geometry(obj)
    return ReflectanceField.open(field.commit())


def pixels_from_texels(baker, camera, values):
    """A layer's texel ``values (H_t, W_t, ...)`` looked up at the camera's pixels (as a
    renderer would: the pixel's ray, the UV of its hit, bilinear over covered texels).
    Returns ``(rows, cols, looked-up values)`` of the pixels whose four texels are covered."""
    cam = baker.field.camera(camera)
    o, d = cam.rays()
    hits = Tracer([baker.mesh]).intersect(o, d)
    rows, cols = np.nonzero(hits.valid & baker.field.mask(camera))
    uv = baker.mesh.interpolate(baker.mesh.uvs.astype(np.float64), hits.prim[rows, cols],
                                hits.u[rows, cols], hits.v[rows, cols])
    covered = baker.weight(camera) > 0
    H, W = covered.shape
    taps = texture.texel_taps(uv, covered, W, H)
    ok = taps.coverage > 1 - 1e-9
    taps = taps.take(ok)
    return rows[ok], cols[ok], taps.sample(values)


@pytest.fixture(scope="module")
def linear_field(tmp_path_factory):
    """Two cameras on a sphere; each pixel's function is linear in its coordinates (so the
    bilinear resampling is exact), with a specular part and shadows per light."""
    rng = np.random.default_rng(7)
    basis = LightBasis.from_grid(*GRID)
    n = len(basis)
    mesh = uv_sphere(0.1, rings=64, segments=128)
    cams = [Camera.look_at("left", (-1.0, 0.1, 1.7), (0, 0, 0), 96, 80, 700.0),
            Camera.look_at("right", (1.0, -0.1, 1.7), (0, 0, 0), 96, 80, 700.0)]
    functions, masks, maps, coefficients = {}, {}, {}, {}
    for cam in cams:
        yy, xx = np.mgrid[0:cam.height, 0:cam.width].astype(np.float64)
        a, b, c = (rng.uniform(0.0, 1e-3, (n, 3)), rng.uniform(0.0, 1e-3, (n, 3)),
                   rng.uniform(0.05, 0.1, (n, 3)))
        functions[cam.name] = (xx[..., None, None] * a + yy[..., None, None] * b + c
                               ).astype(np.float32)
        o, d = cam.rays()
        masks[cam.name] = Tracer([mesh]).intersect(o, d).valid
        s = rng.uniform(0.0, 5e-4, n)
        spec = (xx[..., None] * s + 0.01).astype(np.float32)
        lit = np.broadcast_to(rng.random(n) > 0.3, (cam.height, cam.width, n))
        maps[cam.name] = {"specular": (spec, "float32"), "shadow": (lit.copy(), "bool")}
        coefficients[cam.name] = (a, b, c, s, lit[0, 0])
    root = tmp_path_factory.mktemp("linear")
    field = make_field(root / "field", basis, cams, masks, functions, mesh, maps)
    return field, coefficients


def test_a_layer_rendered_from_its_camera_reproduces_the_observation(linear_field):
    field, coefficients = linear_field
    baker = Baker(field, resolution=256)
    H, W = baker.geometry.shape
    n = len(field.basis)
    for cam in field.cameras:
        R = np.zeros((H, W, n, 3), np.float32)
        S = np.zeros((H, W, n), np.float32)
        lit = np.zeros((H, W, n), bool)
        tiles = list(baker.layer_tiles(cam))
        assert tiles and all(np.all(lt.weight > 0) for lt in tiles)
        for lt in tiles:
            assert np.allclose(lt.reflectance(), lt.diffuse + lt.specular[..., None] * WHITE,
                               atol=1e-7)
            R[lt.rows, lt.cols] = lt.reflectance()
            S[lt.rows, lt.cols] = lt.specular
            lit[lt.rows, lt.cols] = lt.shadow
        rows, cols, looked_up = pixels_from_texels(baker, cam, R)
        assert len(rows) > 2000
        a, b, c, s, shadow = coefficients[cam]
        truth = cols[:, None, None] * a + rows[:, None, None] * b + c
        # the pixel's own value, through texels and back: within a small fraction of the
        # function's variation across a pixel
        err = np.abs(looked_up - truth)
        assert np.percentile(err, 99) < 0.05 * a.max() and err.max() < 0.3 * a.max()
        _, _, spec = pixels_from_texels(baker, cam, S)
        assert np.percentile(np.abs(spec - (cols[:, None] * s + 0.01)), 99) < 0.05 * s.max()
        covered = baker.weight(cam) > 0
        assert np.array_equal(lit[covered], np.broadcast_to(shadow, lit[covered].shape))


def test_fitted_maps_blend_over_the_cameras(linear_field):
    field, _ = linear_field
    baker = Baker(field, resolution=128)
    maps = baker.maps()
    covered = maps["coverage"] > 0
    assert np.array_equal(covered, (baker.weight("left") + baker.weight("right")) > 0)
    # no analysis normals: the mesh's; albedo: the response to a uniform unit sky
    assert np.allclose(maps["normal"][covered], baker.geometry.normals[covered], atol=1e-6)
    for cam in field.cameras:
        # texels only this camera sees: the blend is its own value
        only = (baker.weight(cam) > 0) & covered
        only &= sum(baker.weight(c) for c in field.cameras if c != cam) == 0
        assert only.sum() > 100
        H, W = baker.geometry.shape
        R = np.zeros((H, W, len(field.basis), 3), np.float32)
        for lt in baker.layer_tiles(cam):
            R[lt.rows, lt.cols] = lt.reflectance()
        sky = np.repeat(field.basis.solid_angles[None, :, None], 3, axis=2)
        assert np.allclose(maps["albedo"][only], relight_functions(R[only], sky)[0], rtol=1e-4)


def test_the_simulated_head_resamples_within_its_interpolation_error(small_capture, tmp_path):
    field = ReflectanceField.open(ingest(small_capture, tmp_path / "field"))
    baker = Baker(field)
    assert baker.resolution % 32 == 0
    cam = field.cameras[0]
    H, W = baker.geometry.shape
    n = len(field.basis)
    R = np.zeros((H, W, n, 3), np.float32)
    for lt in baker.layer_tiles(cam):
        R[lt.rows, lt.cols] = lt.reflectance()
    rows, cols, looked_up = pixels_from_texels(baker, cam, R)
    assert len(rows) > 0.5 * field.mask(cam).sum()
    truth = PixelGather(field, cam).reflectance(rows, cols)
    # a convex combination of convex combinations of nearby pixels: inside the range of the
    # pixel's 5 x 5 neighbourhood (on the mask)
    mask = field.mask(cam)
    full = np.zeros((field.camera(cam).height, field.camera(cam).width, n, 3), np.float32)
    full[mask] = PixelGather(field, cam).reflectance(*np.nonzero(mask))
    lo = np.full_like(looked_up, np.inf)
    hi = np.full_like(looked_up, -np.inf)
    for dy in range(-2, 3):
        for dx in range(-2, 3):
            y = np.clip(rows + dy, 0, mask.shape[0] - 1)
            x = np.clip(cols + dx, 0, mask.shape[1] - 1)
            on = mask[y, x][:, None, None]
            lo = np.where(on, np.minimum(lo, full[y, x]), lo)
            hi = np.where(on, np.maximum(hi, full[y, x]), hi)
    inside = (looked_up >= lo - 1e-6) & (looked_up <= hi + 1e-6)
    assert inside.mean() > 0.99
    sky = np.repeat(field.basis.solid_angles[None, :, None], 3, axis=2)
    assert psnr(relight_functions(looked_up, sky)[0], relight_functions(truth, sky)[0]) > 30
