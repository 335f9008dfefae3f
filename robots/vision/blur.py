"""SVD blur degree of an image (thesis Eq. 5.1 and Appendix C; Su, Lu and Tan 2011).

An image ``I = sum_i lambda_i u_i v_i^T`` (Eq. C.2); blur moves weight to the largest
singular values, so the share of the top ``k`` singular values,

    beta = sum_{i <= k} lambda_i / sum_i lambda_i,

grows with blur. Computed in windows it gives a blur map; the blurred-region share
``Omega_b / Omega`` is the fraction of windows whose local beta exceeds a threshold, and the
blur degree is ``D = w * beta + (1 - w) * Omega_b / Omega`` (Eq. 5.1; the thesis calls the
weight k, here ``weight`` so that it is not confused with the top-k count).
"""

from __future__ import annotations

from ._cv import cv2
import numpy as np

from ultrasound.errors import ParameterError, ShapeError
from ultrasound.validate import finite_array, in_range

__all__ = ["singular_value_share", "blur_map", "blur_degree", "motion_blur"]


def _grey(image) -> np.ndarray:
    img = finite_array("image", image)
    if img.ndim == 3 and img.shape[2] in (3, 4):
        img = cv2.cvtColor(img.astype(np.uint8) if img.dtype == np.uint8 else img.astype(np.float32),
                           cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    if img.ndim != 2:
        raise ShapeError(f"image must be (rows, cols) grey or (rows, cols, 3) BGR, got {np.shape(image)}")
    return img.astype(np.float64)


def _singular_values(a: np.ndarray) -> np.ndarray:
    """Singular values (descending, last two axes) via the eigenvalues of the smaller Gram
    matrix: ~3x faster than an SVD, and the shares of the top-k values agree to ~1e-12."""
    if a.shape[-2] > a.shape[-1]:
        a = np.swapaxes(a, -1, -2)
    g = a @ np.swapaxes(a, -1, -2)
    ev = np.linalg.eigvalsh(g)[..., ::-1]
    return np.sqrt(np.clip(ev, 0.0, None))


def singular_value_share(image, k: int = 10) -> float:
    """beta: share of the ``k`` largest singular values of a grey image (0..1, higher = blurrier).

    Example
    -------
    >>> round(singular_value_share(np.ones((8, 8)), k=1), 6)   # rank one: all weight in lambda_1
    1.0
    """
    img = _grey(image)
    if not 1 <= int(k) <= min(img.shape):
        raise ParameterError(f"k = {k} must be in [1, {min(img.shape)}] for a {img.shape} image")
    sv = _singular_values(img)
    total = sv.sum()
    return float(sv[:int(k)].sum() / total) if total > 0 else 1.0


def blur_map(image, *, window: int = 20, stride: int = 10, k: int = 3) -> np.ndarray:
    """Local beta over ``window`` x ``window`` patches every ``stride`` pixels.

    Returns
    -------
    ndarray (n_rows, n_cols)
        beta of each patch (flat patches give 1).
    """
    img = _grey(image)
    if int(window) < 4 or int(window) > min(img.shape):
        raise ParameterError(f"window = {window} px must be in [4, {min(img.shape)}]")
    if int(stride) < 1:
        raise ParameterError(f"stride = {stride} px must be >= 1")
    if not 1 <= int(k) <= int(window):
        raise ParameterError(f"k = {k} must be in [1, window = {window}]")
    w, s = int(window), int(stride)
    patches = np.lib.stride_tricks.sliding_window_view(img, (w, w))[::s, ::s]
    shape = patches.shape[:2]
    sv = _singular_values(patches.reshape(-1, w, w))
    total = sv.sum(axis=1)
    beta = np.where(total > 0, sv[:, :int(k)].sum(axis=1) / np.where(total > 0, total, 1.0), 1.0)
    return beta.reshape(shape)


def blur_degree(image, *, weight: float = 0.5, k: int = 10, window: int = 20, stride: int = 10,
                local_k: int = 3, local_threshold: float = 0.95, return_parts: bool = False):
    """Blur degree D = weight * beta + (1 - weight) * Omega_b / Omega (Eq. 5.1).

    Parameters
    ----------
    image : ndarray
        Grey or BGR image.
    weight : float
        Weight of the global beta (0..1).
    k : int
        Top singular values in the global beta.
    window, stride, local_k : int
        Blur-map patch size, step and top-k.
    local_threshold : float
        A patch with local beta above this is blurred. The mean intensity dominates
        lambda_1 of small patches, so with 20 px windows and ``local_k = 3`` sharp textured
        patches already reach beta ~ 0.9; 0.95 separates them from motion blur of a few
        pixels. Calibrate it per camera on a labelled subset.
    return_parts : bool
        Also return ``(beta, omega_ratio)``.

    Returns
    -------
    D : float
        In [0, 1]; higher = blurrier.

    Example
    -------
    >>> rng = np.random.default_rng(0)
    >>> sharp = rng.uniform(0, 255, (120, 160))
    >>> blur_degree(motion_blur(sharp, 15)) > blur_degree(sharp)
    True
    """
    in_range("weight", weight, 0.0, 1.0)
    in_range("local_threshold", local_threshold, 0.0, 1.0)
    img = _grey(image)
    beta = singular_value_share(img, k)
    bmap = blur_map(img, window=window, stride=stride, k=local_k)
    omega = float(np.mean(bmap > local_threshold))
    d = weight * beta + (1.0 - weight) * omega
    return (d, beta, omega) if return_parts else d


def motion_blur(image, length: float, angle: float = 0.0) -> np.ndarray:
    """Linear motion blur of ``length`` px along ``angle`` rad (0 = along the columns' axis, x).

    ``length`` <= 1 returns the image unchanged (as float32 for float input, else same dtype).
    """
    img = np.asarray(image)
    if not np.isfinite(length) or length < 0:
        raise ParameterError(f"length = {length!r} px must be >= 0")
    if length <= 1:
        return img.copy()
    n = int(np.ceil(length)) | 1
    ker = np.zeros((n, n), np.float32)
    c = n // 2
    ts = np.linspace(-0.5 * length, 0.5 * length, 4 * n)
    for t in ts:
        x, y = c + t * np.cos(angle), c + t * np.sin(angle)
        ker[int(np.clip(round(y), 0, n - 1)), int(np.clip(round(x), 0, n - 1))] += 1.0
    ker /= ker.sum()
    out = cv2.filter2D(img.astype(np.float32), -1, ker, borderType=cv2.BORDER_REFLECT)
    return np.clip(out, 0, 255).astype(img.dtype) if img.dtype == np.uint8 else out
