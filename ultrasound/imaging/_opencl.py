"""The OpenCL back end (pyopencl): one work item per image point (internal).

Uses the same float32 tables and padded traces as the numba back end (:mod:`._prep`).
The context (a GPU if any platform offers one, else the first device, e.g. PoCL on the
CPU; ``PYOPENCL_CTX`` overrides), its queue and the compiled programs are created once
per process and cached.
"""

from __future__ import annotations

import numpy as np

from ..errors import BackendError
from ._job import Job
from ._prep import prepare

_SOURCE = r"""
#ifdef COMPLEX
typedef float2 T;
#define ZERO ((float2)(0.0f, 0.0f))
#define ABS2(v) dot(v, v)
#else
typedef float T;
#define ZERO 0.0f
#define ABS2(v) ((v) * (v))
#endif

__kernel void das(__global const T *traces, __global const long *ptx, __global const long *prx,
                  __global const float *dtx, __global const float *drx,
                  const int n_pairs, const int row, const int n_pix, const float off,
                  const float hi, __global T *out
#ifdef CF
                  , __global float *energy
#endif
                  )
{
    const int p = get_global_id(0);
    if (p >= n_pix) return;
    T acc = ZERO;
#ifdef CF
    float en = 0.0f;
#endif
    for (int k = 0; k < n_pairs; ++k) {
        float s = dtx[ptx[k] * (long)n_pix + p] + drx[prx[k] * (long)n_pix + p] + off;
        s = fmin(fmax(s, 0.0f), hi);
        const int i = (int)s;
        const float f = s - (float)i;
        __global const T *tr = traces + (long)k * row;
        const T v0 = tr[i];
        const T v = v0 + f * (tr[i + 1] - v0);
        acc += v;
#ifdef CF
        en += ABS2(v);
#endif
    }
    out[p] = acc;
#ifdef CF
    energy[p] = en;
#endif
}
"""

_STATE: dict = {}


def _context():
    """The cached (context, queue, cl module); BackendError if OpenCL cannot run."""
    if "ctx" in _STATE:
        return _STATE["ctx"], _STATE["queue"], _STATE["cl"]
    try:
        import pyopencl as cl
    except ImportError as exc:  # pragma: no cover - pyopencl is a hard dependency
        raise BackendError(f"backend 'opencl' needs pyopencl, which failed to import: {exc}") from None
    import os
    try:
        if os.environ.get("PYOPENCL_CTX"):
            ctx = cl.create_some_context(interactive=False)
        else:
            platforms = cl.get_platforms()
            devices = [d for p in platforms for d in p.get_devices()]
            if not devices:
                raise BackendError("backend 'opencl': no OpenCL device found "
                                   "(install pocl, e.g. pip install 'pyopencl[pocl]')")
            gpus = [d for d in devices if d.type & cl.device_type.GPU]
            ctx = cl.Context([(gpus or devices)[0]])
    except BackendError:
        raise
    except Exception as exc:  # pyopencl raises LogicError/RuntimeError without a platform
        raise BackendError(f"backend 'opencl': no usable OpenCL platform ({exc}); "
                           "install pocl, e.g. pip install 'pyopencl[pocl]'") from None
    _STATE.update(ctx=ctx, queue=cl.CommandQueue(ctx), cl=cl, programs={})
    return ctx, _STATE["queue"], cl


def _kernel(is_complex: bool, cf: bool):
    ctx, _, cl = _context()
    key = (is_complex, cf)
    progs = _STATE["programs"]
    if key not in progs:
        opts = (["-DCOMPLEX"] if is_complex else []) + (["-DCF"] if cf else [])
        try:
            progs[key] = cl.Program(ctx, _SOURCE).build(options=opts)
        except Exception as exc:  # pragma: no cover - a broken driver
            raise BackendError(f"backend 'opencl': kernel build failed: {exc}") from None
    return cl.Kernel(progs[key], "das")


def device_name() -> str:
    """Name of the OpenCL device in use (starts the context)."""
    ctx, _, _ = _context()
    d = ctx.devices[0]
    return f"{d.platform.name}: {d.name}"


def run(job: Job):
    """Delay-and-sum; returns ``(sum, energy or None)``, both ``(P,)``."""
    is_complex = job.data.dtype.kind == "c"
    out = np.zeros(job.n_pix, dtype=np.complex64 if is_complex else np.float32)
    energy = np.zeros(job.n_pix, dtype=np.float32) if job.coherence else None
    if job.n_pix == 0:
        return out, energy
    ctx, queue, cl = _context()
    knl = _kernel(is_complex, job.coherence)
    prep = prepare(job)
    mf = cl.mem_flags
    ro = mf.READ_ONLY | mf.COPY_HOST_PTR

    def buf(a):
        return cl.Buffer(ctx, ro, hostbuf=np.ascontiguousarray(a))

    b_out = cl.Buffer(ctx, mf.WRITE_ONLY, out.nbytes)
    args = [buf(prep.traces), buf(prep.ptx.astype(np.int64)), buf(prep.prx.astype(np.int64)),
            buf(prep.dtx), buf(prep.drx), np.int32(prep.traces.shape[0]),
            np.int32(prep.traces.shape[1]), np.int32(job.n_pix), np.float32(prep.off),
            np.float32(prep.hi), b_out]
    if job.coherence:
        b_en = cl.Buffer(ctx, mf.WRITE_ONLY, energy.nbytes)
        args.append(b_en)
    knl.set_args(*args)
    local = 64
    glob = ((job.n_pix + local - 1) // local) * local
    cl.enqueue_nd_range_kernel(queue, knl, (glob,), (local,))
    cl.enqueue_copy(queue, out, b_out)
    if job.coherence:
        cl.enqueue_copy(queue, energy, b_en)
    queue.finish()
    return out, energy
