"""Facts about the real motion-capture files: frames, markers, rate, missing ratio, label matching.

For every C3D file of ``DATA/mocap``: what :func:`shellfit.io.c3d.read_c3d` reads (frames, markers,
frame rate, fraction of missing marker positions) and how its labels match each marker layout of
``markers_smpl_topology.json`` (:func:`shellfit.body.labels.match_labels`: matched, unknown,
missing), with the layout :func:`~shellfit.body.labels.choose_layout` picks. Writes
``experiments/results/mocap_files.json``; the README's file facts come from it.

    python -m experiments.mocap_files [--data ../shared/data]
"""
from __future__ import annotations

import argparse
from pathlib import Path

from experiments._record import REPO, RESULTS, Run


def file_facts(path: Path, layouts: dict) -> dict:
    """One file's reading and its label matches against every layout."""
    from shellfit.body.labels import choose_layout, match_labels
    from shellfit.io.c3d import read_c3d

    seq = read_c3d(path)
    row = {"file": path.name, **{k: v for k, v in seq.summary().items() if k != "labels"}, "layouts": {}}
    for name, names in layouts.items():
        m = match_labels(seq.labels, names, report=False).summary()
        row["layouts"][name] = {"matched": m["matched"], "unknown": m["unknown_count"], "missing": m["missing"]}
    row["chosen_layout"] = choose_layout(seq.labels, layouts, report=False)[0]
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(REPO.parent / "shared" / "data"))
    ap.add_argument("--out", default=str(RESULTS / "mocap_files.json"))
    args = ap.parse_args(argv)
    run = Run(argv)
    from shellfit.body.markers import load_marker_layout

    folder = Path(args.data) / "mocap"
    spec = folder / "markers_smpl_topology.json"
    layouts = {name: list(load_marker_layout(spec, name)) for name in ("CMU", "MPI")}
    rows = [file_facts(p, layouts) for p in sorted(folder.glob("*.c3d"))]
    for r in rows:
        print(f"{r['file']:18s} {r['frames']:5d} frames {r['markers']:3d} markers {r['rate']:.0f} Hz "
              f"missing {r['missing_ratio']:.3f} layout {r['chosen_layout']} "
              + " ".join(f"{k}: {v.get('matched')}" for k, v in r["layouts"].items()))
    run.write_json(Path(args.out), {"files": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
