import sys, time, pickle, json, numpy as np, torch
sys.path.insert(0, '/work/main')
torch.set_num_threads(1)
from data_tools.synthetic import clothed_scans, posed_sequences
from shellfit.body import BodyModel
from shellfit.body.rotations import axis_angle_to_matrix
from shellfit.fitting.clothing import ClothingConfig, ShapeUnderClothing, point_to_surface_rms
from shellfit.fitting.clothing_template import vertex_labels
from shellfit.fitting import clothing_joint as cj
mname, s, style = sys.argv[1], int(sys.argv[2]), sys.argv[3]
confs = json.loads(sys.argv[4])
MOTIONS = {"A": dict(seed=7, pose_scale=0.2, num_keyposes=2), "B": dict(seed=11, pose_scale=0.3, num_keyposes=3)}
model = BodyModel.default(dtype=torch.float64)
seqs = posed_sequences(model, 3, 6, **MOTIONS[mname])
scans = clothed_scans(model, seqs, subject=s, style=style, num_points=6000, seed=100 + s)
d = pickle.load(open(f'/tmp/cl/res_{mname}{s}{style}.pkl', 'rb')); res = d['res']
fitter = ShapeUnderClothing(model, ClothingConfig()); body = fitter.body
rng = np.random.default_rng(0)
pts, labs = [], []
for x, lab in zip(scans.points, scans.labels):
    keep = np.sort(rng.choice(len(x), 2500, replace=False)); pts.append(x[keep]); labs.append(lab[keep])
z = res['shape']; Rs = [axis_angle_to_matrix(p) for p in res['pose']]; ts = list(res['transl'])
C = body.rest(z)[0] + res['garment_offsets']
skin = vertex_labels(body, z, res['garment_offsets'], Rs, ts, pts, labs)
skin_f = (skin > 0.5)[body.faces_np].all(1)
def err(z, Rs, ts):
    rv, rj = body.rest(z)
    return np.round([point_to_surface_rms(b.numpy(), body.pose(rv, rj, R, t)['verts'], model.faces)*1000 for b, R, t in zip(scans.body_vertices, Rs, ts)], 2)
print('start', err(z, Rs, ts))
for stages in confs:
    t0 = time.process_time()
    z1, R1, t1 = z, Rs, ts
    for c in stages:
        c = dict(c); it = c.pop('iterations', 30)
        terms = cj.JointTerms(**c)
        z1, R1, t1, cost = cj.joint_sequence_fit(body, z1, C, R1, t1, pts, labs, terms, iterations=it, skin_faces=skin_f)
    c = stages; rounds = 1
    e = err(z1, R1, t1)
    print(c, it, rounds, 'cpu', round(time.process_time()-t0, 1), 'rms', round(float(np.sqrt((e**2).mean())), 2), e, torch.sigmoid(z1).numpy().round(2), flush=True)
print('true', d['phen'].numpy().round(2))
