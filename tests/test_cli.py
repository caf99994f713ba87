"""The ``shellfit`` command as a user runs it (issue 19): strict JSON on stdout, option validation,
output safety (refused folders, stale files, atomic writes, umask), truncated C3D files, bad input
files, Ctrl-C, and the cheap-import rule behind the fast start-up (timed in
experiments/benchmarks/bench_cli.py, never here)."""
import json
import os
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from shellfit.cli import main
from shellfit.cli.common import join_dash_values, parse_frames
from shellfit.io.files import atomic_path, check_out_dir, dumps_json, staged_dir, write_json
from shellfit.mesh import bend_cylinder, cylinder, save_mesh

ROOT = Path(__file__).resolve().parents[1]


def run_cli(*args, umask=None, timeout=600, **kw):
    """``python -m shellfit ARGS`` in a subprocess with this checkout first on the path."""
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    pre = (lambda: os.umask(umask)) if umask is not None else None
    return subprocess.run([sys.executable, "-m", "shellfit", *map(str, args)], capture_output=True, text=True,
                          env=env, timeout=timeout, preexec_fn=pre, **kw)


def one_line_error(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


@pytest.fixture
def tubes(tmp_path):
    v, f = cylinder(8, 6, radius=0.3, length=1.5)
    return [save_mesh(tmp_path / f"t{i}.ply", bend_cylinder(v, a), f) for i, a in enumerate([0.0, 0.7, -0.4])]


def _c3d(path, frames=6, nan=False, labels=None):
    from shellfit.body.markers import MarkerSet
    from shellfit.io.c3d import write_c3d

    names = labels or ["Subj:" + n for n in MarkerSet.default_cmu().names]
    g = np.random.default_rng(0)
    pts = 0.5 + 0.1 * g.standard_normal((frames, len(names), 3))
    if nan:
        pts[:] = np.nan
    return write_c3d(path, pts, names, rate=120.0)


# ---------------------------------------------------------------- item 6: strict JSON on stdout
def test_json_stdout_holds_only_strict_json(tmp_path, tubes):
    for args in (["energy", tubes[0], tubes[1], "--json"],
                 ["geodesic", tubes[0], tubes[1], "--steps", "2", "--eta", "0.01", "--out", tmp_path / "g", "--json"],
                 ["build-model", *tubes, "--method", "pca", "--out", tmp_path / "m.npz", "--json"],
                 ["c3d", "info", _c3d(tmp_path / "a.c3d"), "--json"]):
        r = run_cli(*args, "-v")
        assert r.returncode == 0, r.stderr
        out = json.loads(r.stdout, parse_constant=lambda c: pytest.fail(f"non-strict JSON constant {c}"))
        assert isinstance(out, dict) and out


def test_json_stdout_moves_c_level_fd1_output_to_stderr():
    code = ("import ctypes, os, sys\n"
            "from shellfit.cli.common import json_stdout\n"
            "with json_stdout(True) as real:\n"
            "    os.write(1, b'CHOLMOD warning: not positive definite\\n')\n"
            "    ctypes.CDLL(None).printf(b'printf on fd 1\\n')\n"
            "    print('python print')\n"
            "real.write('{\"ok\": true}\\n')\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                       env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout) == {"ok": True}
    assert "CHOLMOD warning" in r.stderr and "printf on fd 1" in r.stderr and "python print" in r.stderr


def test_strict_json_refuses_nan(tmp_path):
    with pytest.raises(ValueError, match="rms_mm"):
        dumps_json({"a": 1.0, "rms_mm": float("nan")})
    with pytest.raises(ValueError, match=r"x\[1\]"):
        write_json(tmp_path / "s.json", {"x": [1.0, float("inf")]})
    assert not list(tmp_path.iterdir())
    assert json.loads(dumps_json({"a": np.float64(2.0), "b": np.arange(2)})) == {"a": 2.0, "b": [0, 1]}


# ---------------------------------------------------------------- item 7 / 11: option validation
BAD_OPTIONS = [
    (["energy", "A", "B", "--eta", "nan"], "--eta"),
    (["energy", "A", "B", "--eta", "inf"], "--eta"),
    (["energy", "A", "B", "--mu", "nan"], "--mu"),
    (["energy", "A", "B", "--mu", "0"], "--mu"),
    (["geodesic", "A", "B", "--steps", "0"], "--steps"),
    (["geodesic", "A", "B", "--tol", "nan"], "--tol"),
    (["mean", "A", "B", "--weights", "1", "nan"], "--weights"),
    (["build-model", "A", "B", "--eta", "-1", "--out", "m.npz"], "--eta"),
    (["build-model", "A", "B", "--variance", "1.5", "--out", "m.npz"], "--variance"),
    (["build-model", "A", "B", "--modes", "0", "--out", "m.npz"], "--modes"),
    (["project", "M", "A", "--modes", "-2"], "--modes"),
    (["demo", "--modes", "0"], "--modes"),
    (["demo", "--shapes", "1"], "--shapes"),
    (["demo", "--eta", "nan"], "--eta"),
    (["match", "A", "B", "--out", "o", "--k", "0"], "--k"),
    (["edit", "M", "--handles", "h.json", "--out", "e.ply", "--fit-iters", "-1"], "--fit-iters"),
    (["edit", "M", "--handles", "h.json", "--out", "e.ply", "--soft", "nan"], "--soft"),
    (["body", "sample", "default", "--out", "b.ply", "--random-pose", "-1"], "--random-pose"),
    (["body", "sample", "default", "--out", "b.ply", "--random-pose", "nan"], "--random-pose"),
    (["fit-mocap", "F", "--out", "o", "--gamma", "nan"], "--gamma"),
    (["fit-mocap", "F", "--out", "o", "--window", "0"], "--window"),
    (["fit-mocap", "F", "--out", "o", "--meshes-every", "-1"], "--meshes-every"),
    (["fit-mocap", "F", "--out", "o", "--frames", "1:2:0"], "--frames"),
    (["estimate-shape", "S", "--out", "o", "--points", "0"], "--points"),
    (["estimate-shape", "S", "--out", "o", "--template-rounds", "-1"], "--template-rounds"),
]


@pytest.mark.parametrize("argv,option", BAD_OPTIONS, ids=[" ".join(a[:1] + a[-2:]) for a, _ in BAD_OPTIONS])
def test_bad_numeric_option_refused_before_work(argv, option, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    line = one_line_error(capsys.readouterr().err)
    assert option in line and "error" in line
    assert not list(tmp_path.iterdir())                          # nothing written (demo: no inputs/)


def test_render_elevation_nan_refused(capsys):
    pytest.importorskip("viewer")
    assert main(["render", "m.ply", "--out", "x.png", "--elevation", "nan"]) == 2
    assert "--elevation" in one_line_error(capsys.readouterr().err)


def test_frames_with_a_leading_dash(tmp_path, capsys):
    assert join_dash_values(["fit-mocap", "f", "--frames", "-5:-5"]) == ["fit-mocap", "f", "--frames=-5:-5"]
    assert join_dash_values(["--frames", "-v"]) == ["--frames", "-v"]
    assert parse_frames("-5:-5") == slice(-5, -5) and parse_frames("-1") == slice(-1, None)
    assert list(range(10))[parse_frames("-3:")] == [7, 8, 9]
    # accepted as a value (no "expected one argument"); an empty selection is then refused clearly
    f = _c3d(tmp_path / "a.c3d")
    assert main(["fit-mocap", str(f), "--frames", "-5:-5", "--out", str(tmp_path / "o")]) == 2
    assert "selects no frame" in one_line_error(capsys.readouterr().err)


# ---------------------------------------------------------------- item 7: degenerate results refused
def test_degenerate_inputs_refused(tmp_path, tubes, capsys):
    from shellfit.mesh import load_mesh

    assert main(["build-model", str(tubes[0]), str(tubes[0]), "--method", "pca",
                 "--out", str(tmp_path / "m.npz")]) == 2
    assert "do not vary" in one_line_error(capsys.readouterr().err)
    assert not (tmp_path / "m.npz").exists()
    assert main(["build-model", *map(str, tubes), "--method", "pca", "--out", str(tmp_path / "m.npz")]) == 0
    capsys.readouterr()
    v, f = load_mesh(tubes[1])
    v[f[0, 1]] = v[f[0, 0]]                                      # a zero-area triangle
    bad = save_mesh(tmp_path / "degenerate.ply", v, f)
    assert main(["project", str(tmp_path / "m.npz"), str(bad), "--json"]) == 2
    line = one_line_error(capsys.readouterr().err)
    assert "degenerate" in line and "degenerate.ply" in line
    # non-manifold input of a shell model: refused, naming the file
    v, f = load_mesh(tubes[0])
    a, b, n = int(f[0, 0]), int(f[0, 1]), v.shape[0]
    v2 = torch.cat([v, torch.tensor([[3.0, 3.0, 3.0], [-3.0, 3.0, 3.0]], dtype=v.dtype)])
    f2 = torch.cat([f, torch.tensor([[a, b, n], [b, a, n + 1]])])   # edge (a, b) in 3 or 4 triangles
    nm = save_mesh(tmp_path / "nonmanifold.ply", v2, f2)
    assert main(["build-model", str(nm), str(nm), "--method", "shell-pca", "--out", str(tmp_path / "s.npz")]) == 2
    assert "nonmanifold.ply" in one_line_error(capsys.readouterr().err)


def test_fit_mocap_refuses_missing_markers(tmp_path, capsys):
    allnan = _c3d(tmp_path / "nan.c3d", nan=True)
    assert main(["fit-mocap", str(allnan), "--out", str(tmp_path / "o")]) == 2
    line = one_line_error(capsys.readouterr().err)
    assert "nan.c3d" in line and "every marker is missing" in line
    from shellfit.io.c3d import read_c3d, write_c3d
    seq = read_c3d(_c3d(tmp_path / "a.c3d"))
    pts = seq.points.copy()
    pts[2] = np.nan                                              # frame 2: every marker missing
    f = write_c3d(tmp_path / "gap.c3d", pts, seq.labels, rate=120.0)
    assert main(["fit-mocap", str(f), "--out", str(tmp_path / "o")]) == 2
    assert "no visible marker (frames 2)" in one_line_error(capsys.readouterr().err)
    assert not (tmp_path / "o").exists()


def test_fit_mocap_with_a_pca_model_says_so(tmp_path, tubes, capsys):
    assert main(["build-model", *map(str, tubes), "--method", "pca", "--out", str(tmp_path / "pca.npz")]) == 0
    capsys.readouterr()
    f = _c3d(tmp_path / "a.c3d")
    assert main(["fit-mocap", str(f), "--model", str(tmp_path / "pca.npz"), "--out", str(tmp_path / "o")]) == 2
    line = one_line_error(capsys.readouterr().err)
    assert "'pca'" in line and "Shell PGA" in line and "pca.npz" in line


def test_mesh_outputs_need_a_mesh_suffix(tmp_path, tubes, capsys):
    assert main(["mean", *map(str, tubes), "--out", str(tmp_path / "m.xyz")]) == 2
    line = one_line_error(capsys.readouterr().err)
    assert "m.xyz" in line and ".ply" in line and "PointCloud" not in line
    assert main(["body", "sample", "default", "--out", str(tmp_path / "b.xyz")]) == 2
    assert ".xyz" in one_line_error(capsys.readouterr().err)
    with pytest.raises(ValueError, match="cannot write a triangle mesh"):
        save_mesh(tmp_path / "x.xyz", *cylinder(4, 3))


def test_edit_checks_model_out_before_writing_out(tmp_path, capsys):
    (tmp_path / "h.json").write_text('{"indices": [0], "targets": [[0, 0, 0]]}')
    (tmp_path / "m.npz").write_bytes(b"")
    rc = main(["edit", str(tmp_path / "m.npz"), "--handles", str(tmp_path / "h.json"), "--out",
               str(tmp_path / "e.ply"), "--model-out", str(tmp_path / "model.xyz")])
    assert rc == 2 and "--model-out" in one_line_error(capsys.readouterr().err)
    assert not (tmp_path / "e.ply").exists()


# ---------------------------------------------------------------- item 11: bad scan folders
def _scan_folder(folder, nan=False, truncate_gt=False):
    import trimesh

    folder.mkdir()
    pts = np.random.default_rng(0).standard_normal((50, 3))
    if nan:
        pts[7] = np.nan
    trimesh.PointCloud(pts).export(folder / "scan_000.ply")
    np.savez_compressed(folder / "ground_truth.npz", labels_000=np.zeros(50, dtype=np.int64))
    if truncate_gt:
        data = (folder / "ground_truth.npz").read_bytes()
        (folder / "ground_truth.npz").write_bytes(data[: len(data) // 2])
    return folder


def test_estimate_shape_bad_scan_folders_named(tmp_path, capsys):
    trunc = _scan_folder(tmp_path / "trunc", truncate_gt=True)
    assert main(["estimate-shape", str(trunc), "--out", str(tmp_path / "o"), "--labels",
                 str(trunc / "ground_truth.npz")]) == 2
    line = one_line_error(capsys.readouterr().err)
    assert "ground_truth.npz" in line and "not a readable .npz" in line
    nan = _scan_folder(tmp_path / "nan", nan=True)
    t0 = time.process_time()
    assert main(["estimate-shape", str(nan), "--out", str(tmp_path / "o")]) == 2
    line = one_line_error(capsys.readouterr().err)
    assert "scan_000.ply" in line and "NaN or Inf" in line
    assert time.process_time() - t0 < 30                          # at load time, not after the fit
    assert not (tmp_path / "o").exists()


# ---------------------------------------------------------------- item 8 / 9: output folders
def test_match_refuses_a_foreign_non_empty_folder(tmp_path, tubes, capsys):
    out = tmp_path / "precious"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    assert main(["match", *map(str, tubes), "--out", str(out)]) == 2
    line = one_line_error(capsys.readouterr().err)
    assert "not empty" in line and "--overwrite" in line
    assert [p.name for p in out.iterdir()] == ["notes.txt"]
    model = tmp_path / "model.npz"
    model.write_bytes(b"data")
    assert main(["match", *map(str, tubes), "--out", str(model)]) == 2
    assert "is an existing file" in one_line_error(capsys.readouterr().err)
    assert model.read_bytes() == b"data"


def test_check_out_dir_rules(tmp_path):
    assert check_out_dir(tmp_path / "new", "match") == tmp_path / "new"
    (tmp_path / "empty").mkdir()
    check_out_dir(tmp_path / "empty", "match")
    prev = tmp_path / "prev"
    write_json(prev / "summary.json", {"command": "match"})
    check_out_dir(prev, "match")
    with pytest.raises(ValueError, match="not a previous 'geodesic' output"):
        check_out_dir(prev, "geodesic")
    check_out_dir(prev, "geodesic", overwrite=True)


def test_geodesic_leaves_no_stale_path_files(tmp_path, tubes, capsys):
    out = tmp_path / "path"
    args = [str(tubes[0]), str(tubes[1]), "--eta", "0.01", "--out", str(out)]
    assert main(["geodesic", *args, "--steps", "3"]) == 0
    assert len(list(out.glob("path_*.ply"))) == 4
    assert main(["geodesic", *args, "--steps", "1"]) == 0       # a previous geodesic output: replaced
    assert sorted(p.name for p in out.iterdir()) == ["path_00.ply", "path_01.ply", "summary.json"]
    assert json.loads((out / "summary.json").read_text())["steps"] == 1
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_staged_dir_is_all_or_nothing(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "old.txt").write_text("old")
    with pytest.raises(RuntimeError):
        with staged_dir(out) as tmp:
            (tmp / "new.txt").write_text("new")
            raise RuntimeError("boom")
    assert [p.name for p in out.iterdir()] == ["old.txt"]
    with staged_dir(out, keep=("ckpt.pt",)) as tmp:
        (tmp / "new.txt").write_text("new")
    assert [p.name for p in out.iterdir()] == ["new.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_atomic_path_cleans_up_and_names_the_users_path(tmp_path, monkeypatch):
    d = tmp_path / "a_folder"
    d.mkdir()
    with pytest.raises(IsADirectoryError, match="a_folder"):
        with atomic_path(d) as tmp:
            tmp.write_text("x")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_folder"]

    def refuse(*a, **k):
        raise PermissionError(13, "Permission denied", str(a[0]))
    monkeypatch.setattr(os, "replace", refuse)                  # the final rename fails
    with pytest.raises(PermissionError, match=r"cannot write .*out\.txt: Permission denied"):
        with atomic_path(tmp_path / "out.txt") as tmp:
            tmp.write_text("x")
    monkeypatch.undo()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_folder"]   # no temporary file left

    import tempfile
    monkeypatch.setattr(tempfile, "mkstemp", lambda **k: refuse(os.path.join(k["dir"], ".tmp123")))
    with pytest.raises(PermissionError) as info:
        with atomic_path(tmp_path / "mine.ply"):
            pass
    assert "mine.ply" in str(info.value) and ".tmp123" not in str(info.value)


def test_outputs_honour_the_umask(tmp_path, tubes):
    r = run_cli("geodesic", tubes[0], tubes[1], "--steps", "2", "--eta", "0.01", "--out", tmp_path / "g",
                umask=0o027)
    assert r.returncode == 0, r.stderr
    assert stat.S_IMODE((tmp_path / "g").stat().st_mode) == 0o750
    assert stat.S_IMODE((tmp_path / "g" / "path_00.ply").stat().st_mode) == 0o640
    assert stat.S_IMODE((tmp_path / "g" / "summary.json").stat().st_mode) == 0o640
    old = os.umask(0o002)
    try:
        with atomic_path(tmp_path / "f.txt") as tmp:
            tmp.write_text("x")
        with staged_dir(tmp_path / "d") as tmp:
            pass
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "f.txt").stat().st_mode) == 0o664
    assert stat.S_IMODE((tmp_path / "d").stat().st_mode) == 0o775


# ---------------------------------------------------------------- item 10: truncated C3D files
def test_truncated_c3d_exit_2_not_a_crash(tmp_path):
    from shellfit.io.c3d import check_c3d_file

    good = _c3d(tmp_path / "full.c3d", frames=40)
    hdr = check_c3d_file(good)
    data = good.read_bytes()
    assert hdr.frames == 40 and hdr.expected_bytes <= len(data)
    for n, name in ((2000, "head.c3d"), (len(data) // 2, "half.c3d"), (hdr.expected_bytes - 1, "one_less.c3d")):
        (tmp_path / name).write_bytes(data[:n])
        for cmd in (["c3d", "info", tmp_path / name], ["fit-mocap", tmp_path / name, "--out", tmp_path / "o"]):
            r = run_cli(*cmd)
            assert r.returncode == 2, (cmd, r.returncode, r.stderr)
            line = one_line_error(r.stderr)
            assert name in line and "truncated" in line
    (tmp_path / "tiny.c3d").write_bytes(data[:100])
    with pytest.raises(ValueError, match="512-byte header"):
        check_c3d_file(tmp_path / "tiny.c3d")
    (tmp_path / "text.c3d").write_bytes(b"hello" * 200)
    with pytest.raises(ValueError, match="not a C3D file"):
        check_c3d_file(tmp_path / "text.c3d")


@pytest.mark.data
def test_real_c3d_header_matches_its_size(datadir):
    from shellfit.io.c3d import check_c3d_file, read_c3d
    path = datadir / "mocap" / "05_03.c3d"
    hdr = check_c3d_file(path)
    assert hdr.expected_bytes == path.stat().st_size and read_c3d(path).num_frames == hdr.frames


# ---------------------------------------------------------------- item 12: Ctrl-C
def _sigint_default():
    """Child-process set-up: SIGINT at its default disposition. A shell starts a background job with
    SIGINT ignored, children inherit that, and Python then installs no KeyboardInterrupt handler."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _interrupt_when(proc, ready, timeout=300.0):
    t0 = time.time()
    while not ready():
        if proc.poll() is not None or time.time() - t0 > timeout:
            proc.kill()
            pytest.fail(f"the command ended before it could be interrupted: {proc.communicate()}")
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    return proc.communicate(timeout=timeout)


def test_sigint_exit_130_no_traceback_no_temp_files(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = tmp_path / "demo"
    proc = subprocess.Popen([sys.executable, "-m", "shellfit", "demo", "--out", str(out), "--shapes", "8"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            preexec_fn=_sigint_default)
    # interrupt once the staged folder holds the generated inputs (the model is being built)
    _, err = _interrupt_when(proc, lambda: any(tmp_path.glob(".demo.tmp-*/inputs/shape_07.ply")))
    assert proc.returncode == 130, err
    assert one_line_error(err) == "shellfit demo: interrupted"
    assert list(tmp_path.iterdir()) == []                        # no output, no temporary folder


def test_sigint_held_back_during_imports_is_delivered_after():
    code = ("import os, signal, sys\n"
            "from shellfit.cli.common import sigint_blocked\n"
            "try:\n"
            "    with sigint_blocked():\n"
            "        os.kill(os.getpid(), signal.SIGINT)\n"
            "        try:\n"
            "            import trimesh\n"        # catches BaseException in its optional imports
            "        except BaseException:\n"
            "            print('swallowed'); sys.exit(3)\n"
            "        print('import done')\n"
            "except KeyboardInterrupt:\n"
            "    print('interrupt after'); sys.exit(0)\n"
            "sys.exit(4)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       env={**os.environ, "PYTHONPATH": str(ROOT)}, preexec_fn=_sigint_default)
    assert r.returncode == 0 and r.stdout.split() == ["import", "done", "interrupt", "after"], (r.stdout, r.stderr)


def test_keyboard_interrupt_in_a_command_is_one_line(monkeypatch, tubes, capsys):
    import shellfit.cli.shell as shell_cli

    def interrupted(args):
        raise KeyboardInterrupt
    monkeypatch.setattr(shell_cli, "_energy", interrupted)
    assert main(["energy", str(tubes[0]), str(tubes[1])]) == 130
    assert one_line_error(capsys.readouterr().err) == "shellfit energy: interrupted"


@pytest.mark.slow
def test_fit_mocap_checkpoint_resumes_after_an_interrupt(tmp_path):
    from shellfit.body import BodyModel
    from shellfit.body.markers import MarkerSet
    from shellfit.io.c3d import write_c3d

    model, ms = BodyModel.default(dtype=torch.float64), MarkerSet.default_cmu()
    with torch.no_grad():
        v = model(torch.zeros(1, model.num_betas, dtype=torch.float64)).vertices
    T = 40                                      # enough stage II windows left after the first checkpoint to interrupt
    obs = ms.positions(v, model.faces).numpy().repeat(T, 0)
    obs += 0.002 * np.arange(T)[:, None, None]
    f = write_c3d(tmp_path / "walk.c3d", obs, ["S:" + n for n in ms.names], rate=120.0)
    out = tmp_path / "fit"
    args = [sys.executable, "-m", "shellfit", "fit-mocap", str(f), "--out", str(out), "--checkpoint",
            "--window", "1", "--shape-frames", "2", "--stage1-rounds", "1", "--meshes-every", "0", "-v"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            preexec_fn=_sigint_default)
    _, err = _interrupt_when(proc, lambda: (out / "stage2_checkpoint.pt").is_file())
    assert proc.returncode == 130 and "Traceback" not in err, err
    assert sorted(p.name for p in out.iterdir()) == ["stage2_checkpoint.pt"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
    r = subprocess.run(args + ["--json"], capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr
    assert "resuming" in r.stderr and json.loads(r.stdout)["frames"] == T


# ---------------------------------------------------------------- item 5 / issue 21: cheap imports, layering
def test_cli_imports_nothing_heavy_and_library_no_viewer_or_data_tools():
    code = ("import sys, importlib, pkgutil\n"
            "import shellfit.cli\n"
            "p = shellfit.cli.build_parser()\n"
            "heavy = sorted(m for m in ('torch', 'numpy', 'scipy', 'trimesh', 'pyrender') if m in sys.modules)\n"
            "import shellfit\n"
            "for m in pkgutil.walk_packages(shellfit.__path__, 'shellfit.'):\n"
            "    if not m.name.endswith('__main__'):\n"
            "        importlib.import_module(m.name)\n"
            "up = sorted(m for m in sys.modules if m.split('.')[0] in ('data_tools', 'experiments')"
            " or (m.startswith('viewer.') and m != 'viewer._cli'))\n"
            "print(heavy, up)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[] []"


# ---------------------------------------------------------------- item 13: progress and verbosity
def test_progress_bars_on_request_and_quiet(tmp_path, tubes, capsys):
    assert main(["build-model", *map(str, tubes), "--method", "pca", "--out", str(tmp_path / "m.npz"),
                 "--progress"]) == 0
    err = capsys.readouterr().err
    assert "build-model pca" in err and "EuclideanPCA" in err  # the bar, ticking on the library's log records
    assert main(["geodesic", str(tubes[0]), str(tubes[1]), "--steps", "2", "--eta", "0.01", "--progress"]) == 0
    assert "newton" in capsys.readouterr().err
    assert main(["geodesic", str(tubes[0]), str(tubes[1]), "--steps", "2", "--eta", "0.01", "-q"]) == 0
    assert capsys.readouterr().err == ""                        # not a terminal, quiet: nothing on stderr


def test_fit_mocap_wrong_topology_model_mesh_named(tmp_path, tubes, capsys):
    from shellfit.io.c3d import write_c3d

    model = tmp_path / "pga.npz"
    assert main(["build-model", *map(str, tubes), "--method", "pga", "--steps", "2", "--eta", "0.01",
                 "--modes", "1", "--out", str(model)]) == 0
    capsys.readouterr()
    names = [f"m{i}" for i in range(6)]
    (tmp_path / "layout.json").write_text(json.dumps({"CMU": {n: 7 * i for i, n in enumerate(names)}}))
    pts = 0.5 + 0.1 * np.random.default_rng(1).standard_normal((2, len(names), 3))
    c3d = write_c3d(tmp_path / "seq.c3d", pts, names, rate=100.0)
    other = save_mesh(tmp_path / "other.ply", *cylinder(10, 6))              # 60 vertices, the model has 48
    rc = main(["fit-mocap", str(c3d), "--model", str(model), "--layout", "CMU", "--layout-file",
               str(tmp_path / "layout.json"), "--source-mesh", str(tubes[0]), "--model-mesh", str(other),
               "--out", str(tmp_path / "o")])
    assert rc == 2
    line = one_line_error(capsys.readouterr().err)
    assert "--model-mesh" in line and "other.ply" in line and "60 vertices" in line and "48" in line
    rc = main(["fit-mocap", str(c3d), "--model", str(model), "--window", "3", "--out", str(tmp_path / "o")])
    assert rc == 2 and "only for the body model" in one_line_error(capsys.readouterr().err)
    rc = main(["fit-mocap", str(c3d), "--model", str(model), "--subject-prior", "0.1", "--out", str(tmp_path / "o")])
    line = one_line_error(capsys.readouterr().err)
    assert rc == 2 and "--subject-prior" in line and "only for the body model" in line
    rc = main(["fit-mocap", str(c3d), "--subject-prior", "-1", "--out", str(tmp_path / "o")])  # negative weight
    assert rc == 2 and "--subject-prior" in one_line_error(capsys.readouterr().err)
    assert not (tmp_path / "o").exists()


def test_truncated_model_files_named(tmp_path, tubes, capsys):
    model = tmp_path / "m.npz"
    assert main(["build-model", *map(str, tubes), "--method", "pca", "--out", str(model)]) == 0
    capsys.readouterr()
    data = model.read_bytes()
    model.write_bytes(data[: len(data) // 2])
    assert main(["project", str(model), str(tubes[0])]) == 2
    assert "m.npz" in one_line_error(capsys.readouterr().err)
    (tmp_path / "body.npz").write_bytes(b"PK\x03\x04 not really")
    assert main(["body", "info", str(tmp_path / "body.npz")]) == 2
    assert "body.npz" in one_line_error(capsys.readouterr().err)


# ---------------------------------------------------------------- raw meshes (issue 18)
def test_match_repairs_inconsistent_winding_and_strict_refuses(tmp_path, capsys):
    from shellfit.mesh import icosphere

    v, f = icosphere(2)
    v, f = v.numpy(), f.numpy()
    flipped = f.copy()
    idx = np.random.default_rng(0).choice(len(f), len(f) // 3, replace=False)
    flipped[idx] = flipped[idx][:, ::-1]
    a = save_mesh(tmp_path / "a.ply", v * np.array([1.0, 0.8, 0.6]), f)
    b = save_mesh(tmp_path / "b.ply", v * np.array([1.0, 0.7, 0.65]), flipped)
    c = save_mesh(tmp_path / "c.ply", v * np.array([1.0, 0.7, 0.65]), f)
    assert main(["match", str(a), str(b), "--out", str(tmp_path / "raw"), "--json", "--k", "10",
                 "--k-final", "20", "--k-alternatives", "none"]) == 0
    raw = json.loads(capsys.readouterr().out)
    assert raw["repairs"][0] == [] and "flipped the winding" in raw["repairs"][1][0]
    assert main(["match", str(a), str(c), "--out", str(tmp_path / "clean"), "--k", "10",
                 "--k-final", "20", "--k-alternatives", "none"]) == 0
    capsys.readouterr()
    for name in ("p2p_0_1.npy", "p2p_1_0.npy"):  # same maps as the repaired (clean) input
        assert np.array_equal(np.load(tmp_path / "raw" / name), np.load(tmp_path / "clean" / name))
    assert main(["match", str(a), str(b), "--out", str(tmp_path / "strict"), "--strict"]) == 2
    line = one_line_error(capsys.readouterr().err)
    assert "b.ply" in line and "winding" in line
    assert not (tmp_path / "strict").exists()
