"""Numba scatter-add of pixels into voxels for :func:`fusion.debris.compound` (internal).

Serial on purpose: pixels of one image hit the same voxels, so a parallel loop would race on
the sums; one pass over the pixels is memory-bound and about 3x faster than the numpy bincount +
sort + reduceat reference (see docs/debris_map.md).
"""

from ultrasound.jit import njit


@njit(cache=True)
def scatter_add(idx, val, w, sum_w, sum_wv, vmax, count):  # pragma: no cover - compiled
    """Add pixels (flat voxel index ``idx``, -1 = outside; weight 0 = masked) into the sums in place."""
    for k in range(idx.shape[0]):
        i = idx[k]
        if i < 0 or not w[k] > 0.0:
            continue
        v = val[k]
        sum_w[i] += w[k]
        sum_wv[i] += w[k] * v
        if v > vmax[i]:
            vmax[i] = v
        count[i] += 1
