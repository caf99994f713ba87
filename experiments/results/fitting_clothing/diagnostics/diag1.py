import sys, time, pickle, numpy as np, torch
sys.path.insert(0, '/work/main')
torch.set_num_threads(1)
from data_tools.synthetic import clothed_scans, posed_sequences
from shellfit.body import BodyModel
from shellfit.fitting.clothing import ClothingConfig, ShapeUnderClothing, point_to_surface_rms
from shellfit.body.anny import phenotype_to_betas
mname, s, style = sys.argv[1], int(sys.argv[2]), sys.argv[3]
MOTIONS = {"A": dict(seed=7, pose_scale=0.2, num_keyposes=2), "B": dict(seed=11, pose_scale=0.3, num_keyposes=3)}
model = BodyModel.default(dtype=torch.float64)
seqs = posed_sequences(model, 3, 6, **MOTIONS[mname])
scans = clothed_scans(model, seqs, subject=s, style=style, num_points=6000, seed=100 + s)
fitter = ShapeUnderClothing(model, ClothingConfig())
t0 = time.time()
res = fitter.fit(scans.points, scans.labels)
print('time', time.time() - t0)
per = [point_to_surface_rms(b.numpy(), v, model.faces) * 1000 for b, v in zip(scans.body_vertices, res["vertices"])]
print('posed', np.round(per, 2))
ph = seqs.phenotypes[s]
print('true phen', ph.numpy().round(3), 'est', torch.sigmoid(res['shape']).numpy().round(3))
pickle.dump(dict(res={k: v for k, v in res.items()}, phen=ph), open(f'/tmp/cl/res_{mname}{s}{style}.pkl', 'wb'))
