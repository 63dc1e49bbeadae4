"""Speed of the geometry stage (:meth:`frontend.measure.Measurer.measure`) per 10 ms chunk.

Streams a simulated flight log once through the frontend (noise filter, detection, tracking,
RPM), keeping each chunk's filtered events, detections and observer pose, then measures every
chunk again with each :class:`~frontend.measure.Measurer` configuration. Timings on a shared
machine are noisy, so every figure comes with baselines measured in the same run:

- ``frontend`` — the frontend's own processing time per chunk (``Frontend.process``);
- ``numpy sort`` — ``np.sort`` of a chunk's event x coordinates (a plain numpy op on the
  same data, for a machine-independent ratio).

Reported: median and 95th-percentile ms/chunk over all chunks, and the median ratio to each
baseline. Accuracy lives in ``bench/bench_geometry.py``.

Usage::

    .venv/bin/propsense simulate /tmp/m1/validation --scenario validation --duration 3 --force
    .venv/bin/python bench/bench_measure.py /tmp/m1/validation
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from frontend import Frontend, FrontendConfig  # noqa: E402
from frontend.measure import Measurer  # noqa: E402
from propsense.flightlog import FlightLog  # noqa: E402

CONFIGS = {
    "span/main": dict(position_method="span", bz_method="main"),
    "pnp/main": dict(position_method="pnp", bz_method="main"),
    "pnp/fused": dict(position_method="pnp", bz_method="fused"),
    # the same without the PnP range-bias correction (Measurer.pnp_bias_window_s): its cost
    "pnp/main-no-range-correction": dict(position_method="pnp", bz_method="main", pnp_bias_window_s=0.0),
}


def collect(log: FlightLog, detector: str, max_chunks: int):
    """Per chunk: (t_s, events, detections, pose, rpm rows), and the frontend's time per chunk [s]."""
    fe = Frontend(log.meta.camera, log.meta.vehicle, FrontendConfig(detector=detector))
    observer = log.observer()
    chunks, fe_s = [], []
    for chunk in log.iter_chunks():
        t0 = time.perf_counter()
        res = fe.process(chunk)
        fe_s.append(time.perf_counter() - t0)
        pose = observer.transform_at(res.t_s) if observer.covers(res.t_s) else None
        chunks.append((res.t_s, res.events, res.detections, pose, res.rpm))
        if len(chunks) >= max_chunks:
            break
    return chunks, np.asarray(fe_s)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("log_dir", type=Path, help="simulated flight log (propsense simulate ...)")
    ap.add_argument("--detector", default="cc", choices=["cc", "hdbscan"], help="frontend detector")
    ap.add_argument("--max-chunks", type=int, default=300, help="chunks measured")
    ap.add_argument("--repeat", type=int, default=1, help="passes over the chunks per configuration")
    ap.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS), help="configurations")
    args = ap.parse_args(argv)
    log = FlightLog(args.log_dir)
    meta = log.meta
    chunks, fe_s = collect(log, args.detector, args.max_chunks)
    n_ev = np.array([len(c[1]) for c in chunks])
    sort_s = []
    for _, ev, _, _, _ in chunks:
        t0 = time.perf_counter()
        np.sort(ev["x"])
        sort_s.append(time.perf_counter() - t0)
    sort_s = np.asarray(sort_s)
    print(f"{log.root}: {len(chunks)} chunks, median {np.median(n_ev):.0f} filtered events/chunk")
    print(f"  baseline frontend ({args.detector}) {1e3 * np.median(fe_s):7.2f} ms/chunk median | "
          f"numpy sort of x {1e3 * np.median(sort_s):6.3f} ms/chunk median")
    for name in args.configs:
        per = np.zeros(len(chunks))
        for _ in range(args.repeat):
            M = Measurer(meta.camera, meta.vehicle, meta.T_fcu_camera, **CONFIGS[name])
            for i, (t, ev, det, pose, rpm) in enumerate(chunks):
                t0 = time.perf_counter()
                M.measure(t, ev, det, pose, rpm)
                per[i] += time.perf_counter() - t0
        per /= args.repeat
        ratio_fe = np.median(per / np.maximum(fe_s, 1e-9))
        ratio_sort = np.median(per / np.maximum(sort_s, 1e-9))
        print(f"  {name:10s} {1e3 * np.median(per):7.2f} ms/chunk median, p95 {1e3 * np.percentile(per, 95):7.2f} | "
              f"x{ratio_fe:.2f} the frontend's chunk time, x{ratio_sort:.0f} the numpy sort", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
