"""Tests of the offscreen viewer: camera geometry, silhouettes, colours, grids, animations, reports, CLI.

Rendering tests skip only when no offscreen GL platform can be created (the reason names the
missing system packages); everything else fails loudly.
"""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import viewer
from viewer.camera import fit_camera, view_direction
from viewer.geometry import _icosphere, spheres, tubes, validate_mesh_arrays, vertex_normals

RED = (1.0, 0.0, 0.0)
NO_GL = ("no offscreen OpenGL platform", "could not create an offscreen GL context")


def _skip_if_no_gl(exc: RuntimeError):
    """Skip only when no GL platform can be created; any other RuntimeError is a failure."""
    if any(s in str(exc) for s in NO_GL):
        pytest.skip(f"no offscreen GL platform: {exc}")
    raise exc


@pytest.fixture(scope="module")
def renderer():
    try:
        r = viewer.OffscreenRenderer(200)
    except RuntimeError as exc:
        _skip_if_no_gl(exc)
    yield r
    r.close()


@pytest.fixture(scope="module")
def sphere():
    v, f = _icosphere(4)  # 2562 vertices on the unit sphere
    return v, f


def _mask(img, color=(255, 0, 0), tol=40):
    return np.all(np.abs(img.astype(int) - np.asarray(color)) <= tol, axis=-1)


# ---------------------------------------------------------------- pure numpy parts
def test_view_directions_follow_up_axis():
    np.testing.assert_allclose(view_direction("front", "y"), [0, 0, 1])
    np.testing.assert_allclose(view_direction("front", "z"), [0, -1, 0])
    np.testing.assert_allclose(view_direction("top", "z"), [0, 0, 1])
    np.testing.assert_allclose(view_direction("right", "y"), [1, 0, 0])
    np.testing.assert_allclose(view_direction("front", "y", azimuth=90), [1, 0, 0], atol=1e-12)
    d = view_direction("front", "y", elevation=30)
    np.testing.assert_allclose(d, [0, 0.5, np.sqrt(3) / 2], atol=1e-12)
    with pytest.raises(ValueError, match="view"):
        view_direction("sideways")
    with pytest.raises(ValueError, match="up"):
        view_direction("front", "w")


@pytest.mark.parametrize("view,up", [("front", "y"), ("iso", "z"), ("top", "y"), ("left", "z"),
                                     ((1.0, 2.0, -0.5), "y")])
def test_fit_camera_frames_every_point(view, up):
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(500, 3)) * [0.3, 1.0, 0.2] + [2.0, -1.0, 5.0]
    cam = fit_camera(pts, view, up, aspect=1.5, yfov_deg=30, margin=0.1)
    px = cam.project(pts, (300, 200))
    assert np.all(np.isfinite(px))
    assert px[:, 0].min() >= 0.1 * 150 - 1e-6 and px[:, 0].max() <= 300 - 0.1 * 150 + 1e-6
    assert px[:, 1].min() >= 0.1 * 100 - 1e-6 and px[:, 1].max() <= 200 - 0.1 * 100 + 1e-6
    # tight: some point touches the shrunk frustum in one direction
    slack = min(px[:, 0].min() - 15, 285 - px[:, 0].max(), px[:, 1].min() - 10, 190 - px[:, 1].max())
    assert slack < 1e-6
    rot = cam.pose[:3, :3]
    np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-12)
    assert np.linalg.det(rot) == pytest.approx(1.0)


def test_fit_camera_validates():
    with pytest.raises(ValueError, match="points"):
        fit_camera(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="yfov"):
        fit_camera(np.zeros((4, 3)), yfov_deg=0)


def test_vertex_normals_of_sphere_are_radial(sphere):
    v, f = sphere
    n = vertex_normals(v, f)
    np.testing.assert_allclose(np.sum(n * v, axis=1), 1.0, atol=1e-3)


def test_marker_geometry_shapes():
    c = np.array([[0.0, 0, 0], [1, 2, 3]])
    sv, sf, sn = spheres(c, 0.1)
    per = len(sv) // 2
    np.testing.assert_allclose(np.linalg.norm(sv[per:] - c[1], axis=1), 0.1, rtol=1e-5)
    assert sf.max() == len(sv) - 1
    tv, tf, _ = tubes(c, c + [0, 0, 1.0], 0.05, sides=6)
    assert tv.shape == (2 * 2 * 6, 3) and tf.shape == (2 * 2 * 6, 3)
    axis_dist = np.linalg.norm(tv[:, :2] - np.repeat(c[:, :2], 12, axis=0), axis=1)
    np.testing.assert_allclose(axis_dist, 0.05, rtol=1e-5)


def test_validators_name_the_argument():
    v = np.zeros((3, 3))
    with pytest.raises(ValueError, match="verts"):
        validate_mesh_arrays(np.zeros((3, 2)), [[0, 1, 2]])
    with pytest.raises(ValueError, match="faces"):
        validate_mesh_arrays(v, [[0, 1, 3]])
    with pytest.raises(ValueError, match="faces"):
        validate_mesh_arrays(v, [[0.5, 1, 2]])
    with pytest.raises(ValueError, match="verts"):
        validate_mesh_arrays([[0, 0, np.nan]] * 3, [[0, 1, 2]])


def test_scalar_colors_constant_field_is_uniform_mid_colour():
    rgba, rng = viewer.scalar_colors(np.full(10, 3.0), "viridis")
    assert rng == (3.0, 3.0)
    import matplotlib
    np.testing.assert_allclose(rgba, np.tile(matplotlib.colormaps["viridis"](0.5), (10, 1)), atol=1e-6)
    with pytest.raises(ValueError, match="cmap"):
        viewer.scalar_colors(np.arange(3.0), "no_such_map")


def test_import_changes_no_environment():
    code = ("import os; os.environ.pop('PYOPENGL_PLATFORM', None); import viewer, shellfit; "
            "import sys; print('PYOPENGL_PLATFORM' in os.environ, 'pyrender' in sys.modules, "
            "'OpenGL' in sys.modules)")
    env = {k: v for k, v in os.environ.items() if k != "PYOPENGL_PLATFORM"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    assert out.stdout.split() == ["False", "False", "False"]


# ---------------------------------------------------------------- rendering
def test_sphere_silhouette_matches_camera(renderer, sphere):
    v, f = sphere
    size = (200, 200)
    # fit to the sphere plus a far point so the sphere is off-centre in the image
    cam = renderer.fit(np.vstack([v, [[3.0, 2.0, 0.0]]]), "front", "y", size)
    img = renderer.render(v, f, colors=RED, camera=cam, size=size, shading="none")
    assert img.shape == (200, 200, 3) and img.dtype == np.uint8
    red = _mask(img)
    assert red.sum() > 100
    c_col, c_row = cam.project(np.zeros((1, 3)), size)[0]
    assert red[int(c_row), int(c_col)]
    for row, col in [(0, 0), (0, 199), (199, 0), (199, 199)]:
        assert tuple(img[row, col]) == (255, 255, 255)
    rows, cols = np.nonzero(red)
    assert abs(cols.mean() + 0.5 - c_col) < 1.0 and abs(rows.mean() + 0.5 - c_row) < 1.0
    d = np.linalg.norm(cam.position)
    f_px = 0.5 * size[1] / np.tan(0.5 * cam.yfov)
    expected = f_px * np.tan(np.arcsin(1.0 / d))  # projected radius of a unit sphere
    measured = np.sqrt(red.sum() / np.pi)
    assert abs(measured - expected) < 2.0, (measured, expected)


def test_lit_render_is_shaded_not_blank(renderer, sphere):
    v, f = sphere
    img = renderer.render(v, f, view="iso")
    assert img.std() > 10
    fg = np.any(img < 250, axis=-1)
    assert 0.2 < fg.mean() < 0.9
    lum = img[fg].astype(float).mean(axis=1)
    assert lum.max() - lum.min() > 40  # smooth shading varies over the sphere


def test_constant_scalar_field_gives_uniform_colour(renderer, sphere):
    v, f = sphere
    import matplotlib
    img = renderer.render(v, f, scalars=np.full(len(v), 2.0), shading="none", colorbar=False)
    expected = np.round(np.asarray(matplotlib.colormaps["viridis"](0.5)[:3]) * 255)
    inner = _mask(img, expected, tol=0)
    fg = np.any(img != 255, axis=-1)
    assert inner.sum() > 0.95 * fg.sum()  # only anti-aliased rim pixels differ
    # lit: same hue everywhere (chromaticity nearly constant)
    lit = renderer.render(v, f, scalars=np.full(len(v), 2.0), colorbar=False)
    fg = np.any(lit < 245, axis=-1) & (lit.max(axis=-1) > 40)
    chroma = lit[fg].astype(float) / lit[fg].sum(axis=1, keepdims=True)
    assert np.percentile(np.linalg.norm(chroma - np.median(chroma, axis=0), axis=1), 90) < 0.05


def test_colorbar_strip_shows_the_map(renderer, sphere):
    v, f = sphere
    import matplotlib
    img = renderer.render(v, f, scalars=v[:, 1], cmap="plasma", size=(300, 200))
    assert img.shape == (200, 300, 3)
    bar_w = renderer.colorbar_width(300, 200, None)
    strip = img[:, 300 - bar_w:]
    top, bot, x = int(0.12 * 200), int(0.88 * 200), int(0.10 * bar_w) + 2
    cmap = matplotlib.colormaps["plasma"]
    np.testing.assert_allclose(strip[top + 1, x], np.asarray(cmap(1.0)[:3]) * 255, atol=6)
    np.testing.assert_allclose(strip[bot - 2, x], np.asarray(cmap(0.0)[:3]) * 255, atol=6)
    assert np.any(strip[:, x + 8:] < 100)  # tick labels written
    # the field's colours appear on the mesh: top of sphere bright yellow, bottom dark blue
    view = img[:, : 300 - bar_w]
    assert view[:, :, 0].max() > 200


def test_markers_and_lines(renderer, sphere):
    v, f = sphere
    pts = np.array([[0.0, 0.0, 1.2], [0.5, 0.5, 1.0], [np.nan, 0, 0]])
    obs = pts + [0.4, 0.0, 0.0]
    img = renderer.render(v, f, points=pts, observed=obs, point_radius=0.08, colors=(0.8, 0.8, 0.8),
                          shading="none")
    assert _mask(img, (230, 38, 25), tol=10).sum() > 20  # model markers (red)
    assert _mask(img, (38, 89, 230), tol=10).sum() > 20  # observed markers (blue)
    assert _mask(img, (51, 51, 51), tol=10).sum() > 5  # connecting tubes
    with pytest.raises(ValueError, match="observed"):
        renderer.render(v, f, points=pts, observed=obs[:2])
    only_pts = renderer.render(points=v[::10], point_radius=0.05)
    assert only_pts.std() > 5


def test_render_validates_inputs(renderer, sphere):
    v, f = sphere
    with pytest.raises(ValueError, match="scalars"):
        renderer.render(v, f, scalars=np.zeros(5))
    with pytest.raises(ValueError, match="view"):
        renderer.render(v, f, view="diagonal")
    with pytest.raises(ValueError, match="shading"):
        renderer.render(v, f, shading="phong")
    with pytest.raises(ValueError, match="colors"):
        renderer.render(v, f, colors=(2.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="size"):
        renderer.render(v, f, size=(4, 4))


def test_grid_and_strip_sizes(renderer, sphere):
    v, f = sphere
    meshes = [(v * (1 + 0.1 * k), f) for k in range(5)]
    img = viewer.render_grid(meshes, cols=3, cell_size=(64, 48), renderer=renderer)
    assert img.shape == (2 * 48, 3 * 64, 3)
    assert np.all(img[48:, 2 * 64:] == 255)  # padded cell stays background
    labelled = viewer.render_grid(meshes, cols=3, labels=[f"s{k}" for k in range(5)],
                                  row_labels=["a", "b"], cell_size=(64, 48), renderer=renderer)
    assert labelled.shape[1] > 3 * 64 and labelled.shape[0] > 2 * 48
    # shared camera: the largest sphere covers more pixels than the smallest
    cover = [np.any(img[r * 48:(r + 1) * 48, c * 64:(c + 1) * 64] < 250, axis=-1).sum()
             for r, c in [(0, 0), (1, 1)]]
    assert cover[1] > cover[0] * 1.3
    strip = viewer.render_strip(np.stack([v, v * 1.2]), f, cell_size=(40, 60), renderer=renderer)
    assert strip.shape == (60, 80, 3)
    sc = viewer.render_grid(meshes[:2], cols=2, scalars=[v[:, 0], v[:, 1]], cell_size=(64, 64),
                            renderer=renderer)
    assert sc.shape[0] == 64 and sc.shape[1] > 128
    with pytest.raises(ValueError, match="meshes"):
        viewer.render_grid([], cols=2, renderer=renderer)


def test_sequence_turntable_and_animation(renderer, sphere, tmp_path):
    v, f = sphere
    seq = np.stack([v * [1 + 0.2 * t, 1, 1] for t in range(4)])
    frames = viewer.render_sequence(seq, f, size=(64, 64), renderer=renderer)
    assert len(frames) == 4 and frames[0].shape == (64, 64, 3)
    assert np.any(frames[0] != frames[3])
    spin = viewer.turntable(v * [2.0, 1.0, 0.5], f, n_frames=4, size=(64, 64), renderer=renderer)
    assert len(spin) == 4 and np.any(spin[0] != spin[1])
    gif = viewer.animate(frames, tmp_path / "a.gif", fps=10)
    import imageio.v3 as iio
    back = iio.imread(gif, index=None)
    assert back.shape[0] == 4 and back.shape[1:3] == (64, 64)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.gif"]  # no temporary left behind
    with pytest.raises(ValueError, match="path"):
        viewer.animate(frames, tmp_path / "a.avi")
    pytest.importorskip("imageio_ffmpeg", reason="MP4 needs the optional imageio-ffmpeg package")
    mp4 = viewer.animate(frames, tmp_path / "a.mp4", fps=10)
    assert mp4.stat().st_size > 100


def test_save_image_atomic_and_validated(tmp_path):
    img = np.zeros((10, 12, 3), np.uint8)
    p = viewer.save_image(tmp_path / "sub" / "x.png", img)
    from PIL import Image
    assert np.asarray(Image.open(p)).shape == (10, 12, 3)
    with pytest.raises(ValueError, match="img"):
        viewer.save_image(tmp_path / "y.png", img.astype(float))
    assert sorted(q.name for q in (tmp_path / "sub").iterdir()) == ["x.png"]


# ---------------------------------------------------------------- reports
def test_report_writes_html_with_images_tables_plots(tmp_path):
    rep = viewer.Report("demo <report>")
    rep.add_text("first paragraph", heading="Intro")
    rep.add_image(np.full((20, 30, 3), 128, np.uint8), "grey", name="grey")
    rep.add_table({"compactness": 0.9, "modes": 3}, "metrics")
    rep.add_table([{"k": 1, "err": 0.5}, {"k": 2, "err": 0.25}], "curve")
    rep.add_plot(viewer.plot_curves({"shell": [0.5, 0.8, 0.9], "euclid": [0.4, 0.7, 0.85]},
                                    "modes", "compactness"), "compactness")
    rep.add_plot(viewer.plot_cumulative_error({"a": np.linspace(0, 1, 50)}), "cumulative")
    out = rep.write(tmp_path / "rep")
    text = out.read_text()
    assert out.name == "report.html" and "demo &lt;report&gt;" in text
    assert text.count("<img") == 3 and "<table>" in text and "0.9" in text
    pngs = sorted(p.name for p in (tmp_path / "rep").glob("*.png"))
    assert len(pngs) == 3 and "grey.png" in pngs
    for name in pngs:
        assert f"src='{name}'" in text
    assert not [p for p in (tmp_path / "rep").iterdir() if p.name.startswith(".")]
    with pytest.raises(ValueError, match="image"):
        rep.add_image(np.zeros((3, 3)))
    with pytest.raises(FileNotFoundError):
        rep.add_image(tmp_path / "missing.png")


def test_build_report_from_results_folder(tmp_path):
    d = tmp_path / "results"
    d.mkdir()
    viewer.save_image(d / "mean_shape.png", np.zeros((8, 8, 3), np.uint8))
    (d / "metrics.json").write_text(json.dumps({"model": {"compactness": [0.5, 0.9]}, "time_s": 1.5}))
    (d / "table.csv").write_text("k,err\n1,0.5\n2,0.25\n")
    out = viewer.build_report(d)
    text = out.read_text()
    assert "src='mean_shape.png'" in text and "time_s" in text and "model.compactness" in text
    assert "0.25" in text
    with pytest.raises(FileNotFoundError):
        viewer.build_report(tmp_path / "nope")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match="no .png"):
        viewer.build_report(empty)


# ---------------------------------------------------------------- CLI
def _write_ply(path: Path, v, f):
    import trimesh
    trimesh.Trimesh(v, f, process=False).export(path)


def test_cli_render_grid_report(renderer, sphere, tmp_path):
    from viewer._cli import main
    v, f = sphere
    mesh = tmp_path / "s.ply"
    _write_ply(mesh, v, f)
    np.save(tmp_path / "sc.npy", v[:, 2])
    assert main(["render", str(mesh), "--scalars", str(tmp_path / "sc.npy"), "--size", "120x100",
                 "--out", str(tmp_path / "out" / "r.png")]) == 0
    from PIL import Image
    assert np.asarray(Image.open(tmp_path / "out" / "r.png")).shape == (100, 120, 3)
    assert main(["grid", str(mesh), str(mesh), "--cols", "2", "--cell-size", "50", "--no-labels",
                 "--out", str(tmp_path / "out" / "g.png")]) == 0
    assert np.asarray(Image.open(tmp_path / "out" / "g.png")).shape == (50, 100, 3)
    assert main(["report", str(tmp_path / "out")]) == 0
    assert (tmp_path / "out" / "report.html").is_file()
    assert main(["render", str(tmp_path / "missing.ply"), "--out", str(tmp_path / "x.png")]) == 2
    np.save(tmp_path / "bad.npy", np.zeros(3))
    assert main(["render", str(mesh), "--scalars", str(tmp_path / "bad.npy"), "--out",
                 str(tmp_path / "x.png")]) == 2
    assert not (tmp_path / "x.png").exists()
    from shellfit.cli import main as shellfit_main
    assert shellfit_main(["render", str(tmp_path / "missing.ply"), "--out", str(tmp_path / "x.png")]) == 2
    assert shellfit_main(["render", str(mesh), "--view", "top", "--size", "64",
                          "--out", str(tmp_path / "t.png")]) == 0


def test_python_m_viewer_exit_code(tmp_path):
    out = subprocess.run([sys.executable, "-m", "viewer", "report", str(tmp_path / "none")],
                         capture_output=True, text=True)
    assert out.returncode == 2 and "results folder not found" in out.stderr


def test_open_surface_visible_from_both_sides_and_winding_irrelevant(renderer, sphere):
    v, f = sphere
    plane_v = np.array([[-1.0, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]])
    plane_f = np.array([[0, 1, 2], [0, 2, 3]])
    front = renderer.render(plane_v, plane_f, view="front", colors=(0.8, 0.3, 0.3))
    back = renderer.render(plane_v, plane_f, view="back", colors=(0.8, 0.3, 0.3))
    fg_front, fg_back = np.any(front < 250, -1).mean(), np.any(back < 250, -1).mean()
    assert fg_front > 0.5 and abs(fg_front - fg_back) < 0.02
    # the lit back side is not black: its normal is flipped towards the viewer
    assert back[100, 100].astype(int).sum() > 150
    a = renderer.render(v, f, view="iso")
    b = renderer.render(v, f[:, ::-1], view="iso")  # inward winding: flipped for rendering
    assert np.abs(a.astype(int) - b.astype(int)).max() <= 2


def test_odd_sizes_and_settings(sphere):
    v, f = sphere
    try:
        r = viewer.OffscreenRenderer((101, 67), viewer.RenderSettings(msaa=0, shader="pbr"))
    except RuntimeError as exc:
        _skip_if_no_gl(exc)
    try:
        img = r.render(v, f, colors=RED, shading="none")
        assert img.shape == (67, 101, 3)
        cam = r.fit(v, size=(101, 67))
        c_col, c_row = cam.project(np.zeros((1, 3)), (101, 67))[0]
        rows, cols = np.nonzero(_mask(img))
        assert abs(cols.mean() + 0.5 - c_col) < 1.0 and abs(rows.mean() + 0.5 - c_row) < 1.0
        lit = r.render(v, f)
        assert lit.std() > 10
    finally:
        r.close()
    with pytest.raises(ValueError, match="msaa"):
        viewer.OffscreenRenderer(64, viewer.RenderSettings(msaa=3))


def test_osmesa_fallback_renders(tmp_path):
    import ctypes.util
    if not ctypes.util.find_library("OSMesa"):
        pytest.skip("libOSMesa not installed (apt-get install libosmesa6)")
    code = ("import numpy as np, viewer; from viewer.geometry import _icosphere; v, f = _icosphere(2); "
            "img = viewer.render_mesh(v, f, size=64, colors=(1.0, 0, 0), shading='none'); "
            "from viewer._backend import gl_platform; print(gl_platform(), int((img[..., 1] < 50).sum()))")
    env = dict(os.environ, PYOPENGL_PLATFORM="osmesa")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    platform, red = out.stdout.split()
    assert platform == "osmesa" and int(red) > 500


@pytest.mark.data
def test_render_examples_on_real_data(datadir, tmp_path):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
    try:
        import render_examples
    finally:
        sys.path.pop(0)
    try:
        viewer.default_renderer()
    except RuntimeError as exc:
        _skip_if_no_gl(exc)
    assert render_examples.main(["--data", str(datadir), "--out", str(tmp_path)]) == 0
    from PIL import Image
    for name in ["faust_poses_strip", "faust_pca_modes", "cactus_poses_grid", "face_smile_displacement", "faust_markers",
                 "faust_turntable"]:
        img = np.asarray(Image.open(tmp_path / f"{name}.png"))
        assert img.std() > 10 and np.any(img < 200)
    assert (tmp_path / "report.html").read_text().count("<img") == 7


def test_no_gl_platform_error_names_packages(monkeypatch):
    from viewer import _backend
    monkeypatch.setattr(_backend, "_state", {"platform": None, "pyrender": None})
    monkeypatch.delenv("PYOPENGL_PLATFORM", raising=False)
    monkeypatch.setattr(_backend, "_probe_egl", lambda: "libEGL.so.1 not loadable (test)")
    monkeypatch.setattr(_backend, "_probe_osmesa", lambda: "libOSMesa not found")
    with pytest.raises(RuntimeError, match="libegl-mesa0.*libosmesa6"):
        _backend.gl_platform()
    assert "PYOPENGL_PLATFORM" not in os.environ
    monkeypatch.setattr(_backend, "_probe_osmesa", lambda: None)
    assert _backend.gl_platform() == "osmesa" and os.environ["PYOPENGL_PLATFORM"] == "osmesa"


def test_numpy2_shim_makes_pyrender_bounds_work(renderer):
    from viewer._backend import import_pyrender
    pyrender = import_pyrender()
    assert np.infty == np.inf
    import trimesh
    m = pyrender.Mesh.from_trimesh(trimesh.creation.box(extents=(1.0, 2.0, 3.0)))
    np.testing.assert_allclose(m.bounds, [[-0.5, -1, -1.5], [0.5, 1, 1.5]])


def test_faceted_shading_differs_from_smooth(renderer):
    v, f = _icosphere(1)
    smooth = renderer.render(v, f, view="iso").astype(int)
    faceted = renderer.render(v, f, view="iso", shading="faceted").astype(int)
    assert np.abs(smooth - faceted).max() > 20
    fg_s, fg_f = np.any(smooth < 250, -1), np.any(faceted < 250, -1)
    assert (fg_s ^ fg_f).mean() < 0.01  # same silhouette


def test_render_modes_grid_layout(renderer, sphere):
    v, f = sphere
    modes = np.stack([np.tile([1.0, 0, 0], (len(v), 1)), v])  # shift in x, radial growth
    img = viewer.render_modes(v, modes, f, stdevs=[0.5, 0.2], steps=(-1, 0, 1), cell_size=(60, 60),
                              renderer=renderer)
    plain = viewer.render_grid([(v, f)] * 6, cols=3, cell_size=(60, 60), renderer=renderer)
    assert img.shape[0] > plain.shape[0] and img.shape[1] > plain.shape[1]  # captions and row labels
    calls = []
    img2 = viewer.render_modes(v, lambda m, t: calls.append((m, t)) or v * (1 + 0.1 * t), f, stdevs=[1.0, 1.0],
                               steps=(-1, 1), cell_size=(40, 40), renderer=renderer)
    assert calls == [(0, -1.0), (0, 1.0), (1, -1.0), (1, 1.0)] and img2.ndim == 3
    with pytest.raises(ValueError, match="modes"):
        viewer.render_modes(v, modes[:, :10], f, renderer=renderer)


def test_integer_colours_are_0_255_and_ambiguous_ones_warn(caplog):
    from viewer.colors import to_float_rgba
    np.testing.assert_allclose(to_float_rgba([255, 0, 51], 2), [[1, 0, 0.2, 1]] * 2, atol=1e-6)
    np.testing.assert_allclose(to_float_rgba((1.0, 0.5, 0.0), 1), [[1, 0.5, 0, 1]])
    with caplog.at_level("WARNING"):
        to_float_rgba([1, 0, 0], 1)
    assert "read as 0..255" in caplog.text


def test_dropping_a_renderer_keeps_others_working(renderer, sphere):
    v, f = sphere
    tmp = viewer.OffscreenRenderer(64)
    tmp.render(v, f)
    del tmp  # garbage collected without close(): must not end the shared EGL display
    import gc
    gc.collect()
    assert renderer.render(v, f, size=(64, 64)).std() > 5


def test_position_colors_and_transfer_grid(renderer, sphere):
    v, f = sphere
    c = viewer.position_colors(v)
    assert c.min() == pytest.approx(0.1) and c.max() == pytest.approx(0.9)
    np.testing.assert_allclose(c[np.argmax(v[:, 0]), 0], 0.9)
    perm = np.random.default_rng(0).permutation(len(v))
    inv = np.argsort(perm)  # vertex perm[j] of v is vertex j of v[perm]
    img = viewer.render_grid([(v, f), (v[perm], inv[f])], cols=2, mesh_colors=[c, c[perm]], cell_size=(64, 64),
                             renderer=renderer, shading="none")
    # the same surface with permuted vertices but carried colours renders identically
    assert np.abs(img[:, :64].astype(int) - img[:, 64:].astype(int)).max() <= 2
    with pytest.raises(ValueError, match="mesh_colors"):
        viewer.render_grid([(v, f)], cols=1, mesh_colors=[c, c], renderer=renderer)
