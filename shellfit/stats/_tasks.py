"""Module-level task functions run by :func:`shellfit.stats.parallel.parallel_map` (picklable)."""
from __future__ import annotations

import torch

__all__ = ["elastic_average_task", "geodesic_task", "reflect_task", "project_task", "loo_task"]


def elastic_average_task(spec, shapes, weights, init, settings):
    """Weighted elastic average ``(V, 3)`` of ``shapes (N, V, 3)`` with ``weights (N,)``."""
    from shellfit.geodesic import elastic_average

    res = elastic_average(spec.build(), shapes, weights=weights, init=init, settings=settings)
    return torch.as_tensor(res.x).detach()


def geodesic_task(spec, start, end, steps, settings):
    """Discrete geodesic ``(K + 1, V, 3)`` from ``start`` to ``end``."""
    from shellfit.geodesic import geodesic

    res = geodesic(spec.build(), start, end, steps=steps, settings=settings)
    return torch.as_tensor(res.path).detach()


def reflect_task(spec, base, shape, settings=None):
    """Geodesic reflection ``(V, 3)`` of ``shape`` through ``base``."""
    from shellfit.geodesic import reflect

    return torch.as_tensor(reflect(spec.build(), base, shape, settings=settings)).detach()


def project_task(model, verts, n_modes):
    """``model.project(verts, n_modes)`` with tensors detached (for batch projection)."""
    out = model.project(verts, n_modes=n_modes)
    return {k: (v.detach() if isinstance(v, torch.Tensor) else v) for k, v in out.items()}


def loo_task(factory, verts, faces, index, n_modes_list, error_fns):
    """Leave shape ``index`` out, fit ``factory()`` on the rest and reconstruct it with each ``J``.

    Returns ``{error name: [error for J in n_modes_list]}``.
    """
    keep = [i for i in range(verts.shape[0]) if i != index]
    model = factory().fit(verts[keep], faces)
    out = {name: [] for name in error_fns}
    avail = model.num_modes_available
    for j in n_modes_list:
        rec = model.reconstruct(verts[index], n_modes=min(j, avail))
        for name, fn in error_fns.items():
            out[name].append(float(fn(verts[index], rec)))
    return out
