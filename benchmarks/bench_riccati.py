"""The Riccati recursion of ``osqp-mpc``'s SQP in CasADi's SX machine against NumPy, over model sizes.

Per size ``(nx, nu, H)``: the median time of one call of each (random stable models, positive
definite blocks), the build time of the SX function, the largest difference of their closed-loop
maps, the operation count per step that :func:`~solvers.osqp_mpc.riccati.riccati_in_numpy`
compares with its threshold, and which one that rule picks::

    python benchmarks/bench_riccati.py
    python benchmarks/bench_riccati.py --sizes 4,1,50 27,3,20

The rule is right for a size where the picked one is the faster; the last line counts the sizes
where it is not.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from ocp_toolbox.model.buffered import BufferedFunction
from solvers.osqp_mpc.codegen import FlatFunction
from solvers.osqp_mpc.riccati import (
    NUMPY_RICCATI_FROM,
    NumpyRiccati,
    _riccati_inline,
    _riccati_layouts,
    riccati_in_numpy,
    riccati_operations,
)

#: (nx, nu, H): the cart-pole, pendulum and quadrotor sizes, the chain of 3..8 masses at the scale bench's horizons.
SIZES = (
    (2, 1, 40),
    (4, 1, 50),
    (4, 1, 200),
    (6, 2, 40),
    (9, 3, 20),
    (9, 3, 80),
    (15, 3, 20),
    (15, 3, 40),
    (21, 3, 20),
    (27, 3, 10),
    (27, 3, 20),
    (39, 3, 40),
)


def _inputs(nx: int, nu: int, H: int) -> dict[str, np.ndarray | float]:
    rng = np.random.default_rng(0)
    nz = nx + nu
    M = rng.standard_normal((H + 1, nz, nz))
    return {
        "A": np.eye(nx) + 0.05 * rng.standard_normal((H, nx, nx)),
        "B": 0.1 * rng.standard_normal((H, nx, nu)),
        "c": 0.01 * rng.standard_normal((H, nx)),
        "hess": np.einsum("kij,kil->kjl", M, M) + np.eye(nz),
        "lin": rng.standard_normal((H + 1, nz)),
        "floor": 1e-10,
    }


def _median_call(fn, values, budget: float = 0.5) -> float:
    fn(**values)
    times = []
    start = time.perf_counter()
    while len(times) < 5 or (time.perf_counter() - start < budget and len(times) < 200):
        t = time.perf_counter()
        fn(**values)
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", nargs="*", help="sizes as nx,nu,H (default: a grid from 2 to 39 states)")
    args = parser.parse_args()
    sizes = [tuple(int(v) for v in s.split(",")) for s in args.sizes] if args.sizes else SIZES
    print(f"threshold: NumPy from {NUMPY_RICCATI_FROM} operations per step")
    print(
        f"{'nx':>3} {'nu':>3} {'H':>4} {'ops/step':>9} {'SX build s':>10} {'SX us':>9} {'NumPy us':>9} "
        f"{'NumPy/SX':>8} {'max |dT|':>9}  picked"
    )
    wrong = 0
    for nx, nu, H in sizes:
        values = _inputs(nx, nu, H)
        inp, out = _riccati_layouts(H, nx, nu)
        t = time.perf_counter()
        sx = FlatFunction(BufferedFunction(_riccati_inline(inp, H, nx, nu)), inp, out)
        build = time.perf_counter() - t
        npy = NumpyRiccati(H, nx, nu)
        t_sx, t_np = _median_call(sx, values), _median_call(npy, values)
        diff = float(np.abs(out.view(sx(**values), "T") - out.view(npy(**values), "T")).max())
        picked = "numpy" if riccati_in_numpy(H, nx, nu) else "sx"
        right = (picked == "numpy") == (t_np < t_sx)
        wrong += not right
        ops = riccati_operations(H, nx, nu)
        print(
            f"{nx:>3} {nu:>3} {H:>4} {ops:>9} {build:>10.2f} {t_sx * 1e6:>9.1f} {t_np * 1e6:>9.1f} "
            f"{t_np / t_sx:>8.2f} {diff:>9.1e}  {picked}{'' if right else '  (the other is faster)'}"
        )
    print(f"the rule picks the faster one on {len(sizes) - wrong} of {len(sizes)} sizes")


if __name__ == "__main__":
    main()
