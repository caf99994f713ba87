"""``--device`` / ``--linear-solver`` of the shell-space commands (CPU tensors here; a GPU run is a benchmark)."""
import json

import pytest
import torch

from shellfit.cli import main
from shellfit.mesh import save_mesh, sphere_pair


@pytest.fixture
def pair(tmp_path):
    a, b, f = sphere_pair(1)
    save_mesh(tmp_path / "a.ply", a, f)
    save_mesh(tmp_path / "b.ply", b, f)
    return str(tmp_path / "a.ply"), str(tmp_path / "b.ply")


def _json(capsys):
    return json.loads(capsys.readouterr().out)


def test_cg_solver_reaches_the_direct_energy(pair, capsys, tmp_path):
    assert main(["geodesic", *pair, "--steps", "2", "--tol", "1e-10", "--json"]) == 0
    direct = _json(capsys)
    out = tmp_path / "path"
    assert main(["geodesic", *pair, "--steps", "2", "--tol", "1e-10", "--linear-solver", "cg", "--out", str(out),
                 "--json"]) == 0
    cg = _json(capsys)
    assert cg["energy"] == pytest.approx(direct["energy"], rel=1e-10)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["device"] == "cpu" and summary["linear_solver"] == "cg"


def test_mean_with_cg_uses_the_alternating_spider(pair, capsys):
    assert main(["mean", *pair, "--geodesic", "--steps", "2", "--json"]) == 0
    direct = _json(capsys)
    assert main(["mean", *pair, "--geodesic", "--steps", "2", "--linear-solver", "cg", "--json"]) == 0
    assert _json(capsys)["energy"] == pytest.approx(direct["energy"], rel=1e-8)


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_missing_device_is_a_clear_error(pair, capsys):
    assert main(["geodesic", *pair, "--device", "cuda"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--device cuda: no cuda device is available" in err[0]


@pytest.mark.parametrize("argv, message", [(["--device", "gpu"], "expected a device such as cpu"),
                                           (["--device", "cpu", "--linear-solver", "lu"], "invalid choice")])
def test_bad_solver_options_refused(pair, capsys, argv, message):
    assert main(["geodesic", *pair, *argv]) == 2
    assert message in capsys.readouterr().err


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_geodesic_matches_cpu(pair, capsys):
    assert main(["geodesic", *pair, "--steps", "2", "--tol", "1e-10", "--json"]) == 0
    cpu = _json(capsys)
    assert main(["geodesic", *pair, "--steps", "2", "--tol", "1e-10", "--device", "cuda", "--json"]) == 0
    assert _json(capsys)["energy"] == pytest.approx(cpu["energy"], rel=1e-9)
