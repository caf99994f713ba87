"""Shell PGA of the faces data set (4 expressions, 7118 vertices, millimetres, eta = 1.0 (= 1e-6 in metres: the bending weight scales with length squared)), with Shell PCA and
Euclidean PCA alongside: eigenvalues, explained variance, wall times, mean and principal variations.

    python experiments/stats_faces.py [--data ../shared/data] [--out experiments/results/stats_faces]
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from stats_faust import main  # noqa: E402

if __name__ == "__main__":
    main(name="faces", description=__doc__)
