import os; exec(open(os.path.join(os.path.dirname(os.path.abspath(__file__)), 'diag4.py')).read().split("print('start'")[0])
from shellfit.fitting.clothing_body import surface_query, _gm, cloth_penalty
zt = torch.logit(d['phen']); Rt = [axis_angle_to_matrix(p) for p in scans.pose]; tt = list(scans.transl)
terms = cj.JointTerms(template=0.3)
z1, R1, t1, cost = cj.joint_sequence_fit(body, z, C, Rs, ts, pts, labs, terms, iterations=30, skin_faces=skin_f)
names = [n.lower() for n in model.joint_names]; dom = model.weights.argmax(1).numpy()
def part(j):
    n = names[j]
    for k in ('foot', 'toe', 'finger', 'thumb', 'metacarpal', 'wrist', 'lowerarm', 'head', 'neck', 'upperarm', 'spine', 'upperleg', 'lowerleg', 'pelvis', 'clavicle', 'shoulder', 'root', 'breast', 'eye', 'jaw'):
        if k in n: return k
    return 'other'
vpart = np.array([part(j) for j in dom])
for tag, (zz, RR, tt_) in [('truth', (zt, Rt, tt)), ('est', (z1, R1, t1))]:
    rv, rj = body.rest(zz)
    acc = {}
    for f in range(6):
        v = body.pose(rv, rj, RR[f], tt_[f])['verts'].numpy()
        s, face, bary, n = surface_query(pts[f], v, body.faces_np)
        sk = labs[f] == 0
        vid = body.faces_np[face][np.arange(len(face)), bary.argmax(1)]
        ns, nc = sk.sum(), (~sk).sum()
        rs = _gm(s, 0.01)[0] / ns
        rc = cloth_penalty(torch.from_numpy(s), 0.0015).numpy() / nc
        for i in range(len(s)):
            key = ('skin:' if sk[i] else 'cloth:') + vpart[vid[i]] + ('' if sk[i] else (' in' if s[i] < 0 else ' out'))
            acc[key] = acc.get(key, 0) + (rs[i] if sk[i] else rc[i])
    print(tag, 'total', sum(acc.values()))
    for k in sorted(acc, key=lambda k: -acc[k])[:14]: print('   %-22s %.3g' % (k, acc[k]))
