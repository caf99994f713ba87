"""experiments/ is code, experiments/results/ is data: no code under results/, no script edits
sys.path (the package is installed and the scripts run as modules from the repository root), and
the provenance helper records what a result file needs."""
import json
import re
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
EXPERIMENTS = REPO / "experiments"
SYS_PATH_ALLOWED: set = set()  # none: the package is installed


def test_no_code_under_results():
    code = [p.relative_to(REPO) for p in (EXPERIMENTS / "results").rglob("*")
            if p.is_file() and p.suffix in {".py", ".sh", ".ipynb", ".pyc"}]
    assert code == [], f"code under experiments/results/: {code}"


def _expand_braces(pattern: str) -> list:
    m = re.search(r"\{([^}]*)\}", pattern)
    if not m:
        return [pattern]
    return [q for alt in m.group(1).split(",") for q in _expand_braces(pattern[:m.start()] + alt + pattern[m.end():])]


def test_readme_result_files_exist_and_are_indexed():
    """Every ``experiments/results/...`` path (or glob / brace pattern) the top-level README cites
    matches a file, and every concrete one has a row in the index of ``experiments/README.md``."""
    readme = (REPO / "README.md").read_text()
    index = (EXPERIMENTS / "README.md").read_text()
    cited = set(re.findall(r"experiments/results/(?:[^`\s),;{]|\{[^}]*\})+", readme))
    assert cited, "the README cites no result file"
    missing, unindexed = [], []
    for c in sorted(cited):
        rel = c[len("experiments/"):]
        if not any(list(EXPERIMENTS.glob(q.rstrip("/"))) for q in _expand_braces(rel)):
            missing.append(c)
        if not any(ch in c for ch in "*{") and rel not in index:
            unindexed.append(c)
    assert missing == [], f"README cites result files that do not exist: {missing}"
    assert unindexed == [], f"README cites result files missing from experiments/README.md's index: {unindexed}"


def test_no_experiment_script_edits_sys_path():
    bad = []
    for p in EXPERIMENTS.rglob("*.py"):
        rel = p.relative_to(EXPERIMENTS).as_posix()
        if rel.startswith("results/") or rel in SYS_PATH_ALLOWED:
            continue
        if re.search(r"sys\.path\.(insert|append)|sys\.path\s*=", p.read_text()):
            bad.append(rel)
    assert bad == [], f"experiments scripts that edit sys.path: {bad}"


def test_run_records_command_commit_load_and_clocks(tmp_path, monkeypatch):
    from experiments._record import Run

    monkeypatch.setattr(sys, "argv", ["experiments/some_script.py", "--flag", "a b"])
    run = Run()
    path = run.write_json(tmp_path / "sub" / "r.json", {"x": [1, 2]})
    rec = json.loads(path.read_text())
    assert rec["x"] == [1, 2]
    prov = rec["provenance"]
    assert prov["command"].endswith("--flag 'a b'")
    assert prov["git_commit"] == "unknown" or len(prov["git_commit"]) == 40
    assert prov["load_average_start"] is None or len(prov["load_average_start"]) == 3
    assert prov["wall_seconds"] >= 0 and prov["cpu_seconds"] >= 0 and prov["started"] <= prov["written"]
    assert not list((tmp_path / "sub").glob("*.tmp"))  # written through a temporary file
    with pytest.raises(ValueError, match="payload"):
        run.write_json(tmp_path / "bad.json", [1, 2])
    assert Run(["--other"]).command.endswith(" --other")


def test_run_reads_the_commit_when_it_starts(monkeypatch):
    """The commit is read when the run starts, not when it writes: a commit made while a long run goes on is
    not the code that run loaded."""
    from experiments import _record

    _record.code_version.cache_clear()
    calls = []
    real = _record.subprocess.run
    monkeypatch.setattr(_record.subprocess, "run", lambda *a, **k: calls.append(a[0]) or real(*a, **k))
    run = _record.Run([])
    assert any(c[:2] == ["git", "rev-parse"] for c in calls)  # read at the start
    calls.clear()
    run.provenance()
    assert calls == []  # the provenance reuses it
    _record.code_version.cache_clear()
