import sys, time, pickle, numpy as np, torch
sys.path.insert(0, '/work/main')
torch.set_num_threads(1)
from data_tools.synthetic import clothed_scans, posed_sequences
from shellfit.body import BodyModel
from shellfit.fitting.clothing import ClothingConfig, ShapeUnderClothing, point_to_surface_rms
from shellfit.fitting.clothing_template import fit_sequence_shape
from shellfit.body.rotations import axis_angle_to_matrix, matrix_to_axis_angle
mname, s, style = sys.argv[1], int(sys.argv[2]), sys.argv[3]
MOTIONS = {"A": dict(seed=7, pose_scale=0.2, num_keyposes=2), "B": dict(seed=11, pose_scale=0.3, num_keyposes=3)}
model = BodyModel.default(dtype=torch.float64)
seqs = posed_sequences(model, 3, 6, **MOTIONS[mname])
scans = clothed_scans(model, seqs, subject=s, style=style, num_points=6000, seed=100 + s)
d = pickle.load(open(f'/tmp/cl/res_{mname}{s}{style}.pkl', 'rb'))
res = d['res']; ph = d['phen']
fitter = ShapeUnderClothing(model, ClothingConfig())
body = fitter.body
F = model.faces
def err(verts): return np.round([point_to_surface_rms(b.numpy(), v, F) * 1000 for b, v in zip(scans.body_vertices, verts)], 2)
zt = torch.logit(ph)
print('est z', res['shape'].numpy().round(2), 'true z', zt.numpy().round(2))
with torch.no_grad():
    v1 = model(body.betas(zt).expand(6, -1), res['pose'], res['transl']).vertices
print('true shape, est pose', err(v1))
# per joint angle errors
Re = axis_angle_to_matrix(res['pose']); Rt = axis_angle_to_matrix(scans.pose)
ang = matrix_to_axis_angle(Re.transpose(-1,-2) @ Rt).norm(dim=-1)  # (T,J)
names = model.joint_names
top = ang.mean(0).argsort(descending=True)[:12]
print('worst joints (deg mean)', [(names[j], round(float(ang[:, j].mean())*57.3, 1)) for j in top])
# shape fit with true poses from est z
rng = np.random.default_rng(0)
pts, labs = [], []
for x, lab in zip(scans.points, scans.labels):
    keep = np.sort(rng.choice(len(x), 2500, replace=False)); pts.append(x[keep]); labs.append(lab[keep])
Rs = [axis_angle_to_matrix(p) for p in scans.pose]; ts = list(scans.transl)
zf = fit_sequence_shape(body, res['shape'], Rs, ts, pts, labs, sigma_skin=0.01, sigma_cloth=0.0015, shape_prior=1e-7)
print('fit z true poses', zf.numpy().round(2))
with torch.no_grad():
    v2 = model(body.betas(zf).expand(6, -1), scans.pose, scans.transl).vertices
print('shape fit with true pose', err(v2))
for sc in (0.005, 0.01, 0.02):
    zf2 = fit_sequence_shape(body, res['shape'], Rs, ts, pts, labs, sigma_skin=0.01, sigma_cloth=sc, shape_prior=1e-7)
    with torch.no_grad():
        v2 = model(body.betas(zf2).expand(6, -1), scans.pose, scans.transl).vertices
    print('sigma_cloth', sc, zf2.numpy().round(2), err(v2))
zf3 = fit_sequence_shape(body, res['shape'], Rs, ts, pts, labs, sigma_skin=0.01, sigma_cloth=0.0015, shape_prior=0)
with torch.no_grad():
    v2 = model(body.betas(zf3).expand(6, -1), scans.pose, scans.transl).vertices
print('prior 0', zf3.numpy().round(2), err(v2))
