"""Pickle the state handed to the first limb restart (before the joint solve) of one sequence.

Usage: PYTHONPATH=<repo> python diag_restart.py MOTION SUBJECT STYLE OUT.pkl
"""
import pickle
import sys

import torch

import shellfit.fitting.clothing_restart as cr
from data_tools.synthetic import clothed_scans, posed_sequences
from shellfit.body import BodyModel
from shellfit.fitting.clothing import ClothingConfig, ShapeUnderClothing

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[3]))
from fit_clothing import MOTIONS  # noqa: E402


class _Stop(Exception):
    pass


def main():
    mname, s, style, out = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4]
    torch.set_num_threads(1)
    model = BodyModel.default(dtype=torch.float64)
    seqs = posed_sequences(model, 3, 6, **MOTIONS[mname])
    scans = clothed_scans(model, seqs, subject=s, style=style, num_points=6000, seed=100 + s)

    def grab(body, z, C, Rs, ts, pts, labs, jt, skin_v, sf, rc, joint, tag):
        with open(out, "wb") as fh:
            pickle.dump({"z": z, "C": C, "Rs": Rs, "ts": ts, "pts": pts, "labs": labs, "jt": jt, "skin_v": skin_v,
                         "sf": sf, "pose_true": scans.pose, "transl_true": scans.transl, "betas": scans.betas}, fh)
        raise _Stop

    cr.restart_sequence = grab
    try:
        ShapeUnderClothing(model, ClothingConfig(points=2500)).fit(scans.points, scans.labels)
    except _Stop:
        pass


if __name__ == "__main__":
    main()
