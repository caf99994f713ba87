import os; exec(open(os.path.join(os.path.dirname(os.path.abspath(__file__)), 'diag4.py')).read().split("print('start'")[0])
zt = torch.logit(d['phen']); Rt = [axis_angle_to_matrix(p) for p in scans.pose]; tt = list(scans.transl)
for c in [dict(template=0), dict(template=0, sigma_cloth=0.01), dict(template=0, pose_prior=0, temporal=0, stiff_factor=0), dict()]:
    terms = cj.JointTerms(**c)
    tg = cj.temporal_targets(Rs)
    print(c, 'truth', cj.joint_cost(body, zt, C, Rt, tt, pts, labs, terms, targets=cj.temporal_targets(Rt), skin_faces=skin_f),
          'est', cj.joint_cost(body, z, C, Rs, ts, pts, labs, terms, targets=tg, skin_faces=skin_f))
# refine truth with the paper objective and see if it stays
terms = cj.JointTerms(template=0)
z1, R1, t1, cost = cj.joint_sequence_fit(body, zt, None, Rt, tt, pts, labs, terms, iterations=30)
print('truth refined template0', cost, err(z1, R1, t1))
