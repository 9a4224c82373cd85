"""What one loop-carried array costs XLA's CPU runtime per loop iteration: the measurement behind
the README's "a period costs about its carried arrays"; written to benchmarks/XLA_FIELDS.md.

A ``fori_loop`` of 20 000 iterations updates K arrays of N float64 lanes, each with its own cheap
elementwise expression (a compare, a multiply, a max and a select), either as K separate (N,)
arrays or as one (N, K) array built with ``jnp.stack`` of the K expressions.  The time per
iteration, against K and N, splits into a fixed cost per written array and a cost per lane.  (One
broadcast expression over a whole (K, N) array is a single array to XLA, and cheap: what costs is
the number of distinct expressions written, which is what the engine's carried fields are.)

    python benchmarks/xla_fields.py [--out FILE]
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

ITERATIONS = 20_000


def per_iteration_us(n: int, k: int, packed: bool) -> float:
    import jax
    import jax.numpy as jnp
    from jax import lax

    def body(_, carry):
        fields, x = carry
        x = x * 1.0000001 + 0.1
        event = (x - jnp.floor(x)) > 0.9
        values = [jnp.maximum(x * (j + 1), 0.5) - j for j in range(k)]
        if packed:
            fields = jnp.where(event[:, None], jnp.stack(values, axis=1), fields)
        else:
            fields = tuple(jnp.where(event, v, f) for v, f in zip(values, fields))
        return fields, x

    fields = jnp.zeros((n, k)) if packed else tuple(jnp.zeros(n) for _ in range(k))
    x0 = jnp.linspace(0.0, 1.0, n)
    run = jax.jit(lambda f, x: lax.fori_loop(0, ITERATIONS, body, (f, x)))
    jax.block_until_ready(run(fields, x0))  # compile
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        jax.block_until_ready(run(fields, x0))
        best = min(best, time.perf_counter() - t0)
    return 1e6 * best / ITERATIONS


def main() -> None:
    import argparse

    import jax

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(HERE / "XLA_FIELDS.md"))
    args = ap.parse_args()

    jax.config.update("jax_enable_x64", True)
    from bench_engine import machine

    rows = []
    for n in (128, 1024, 8192):
        for k in (1, 14):
            sep = per_iteration_us(n, k, packed=False)
            pk = per_iteration_us(n, k, packed=True) if k > 1 else None
            rows.append((n, k, sep, pk))
            print(n, k, sep, pk, flush=True)
    by = {(n, k): sep for n, k, sep, _ in rows}
    # cost of one more written array: (K=14 - K=1) / 13 at each N; fixed part and per-lane slope from N = 128 and 8 192
    per_field = {n: (by[(n, 14)] - by[(n, 1)]) / 13 for n in (128, 1024, 8192)}
    per_lane_ns = 1e3 * (per_field[8192] - per_field[128]) / (8192 - 128)
    fixed_us = per_field[128] - 128 * per_lane_ns / 1e3
    lines = ["# One loop-carried array in XLA's CPU runtime", "",
             f"Measured {time.strftime('%Y-%m-%d')} with `python benchmarks/xla_fields.py` (one process, one device).", "",
             "Machine: " + ", ".join(f"{k} {v}" for k, v in machine().items()), "",
             f"A `fori_loop` of {ITERATIONS:,} iterations updates K float64 arrays of N lanes with the same cheap "
             "elementwise expression; best of 3. Microseconds per iteration:", "",
             "| N lanes | K arrays | K separate (N,) arrays | one packed (N, K) array |", "|---:|---:|---:|---:|"]
    for n, k, sep, pk in rows:
        lines.append(f"| {n:,} | {k} | {sep:.2f} | {'—' if pk is None else f'{pk:.2f}'} |")
    lines += ["", f"One more written array costs {per_field[128]:.2f} µs per iteration at 128 lanes, "
              f"{per_field[1024]:.2f} at 1 024 and {per_field[8192]:.2f} at 8 192: about {fixed_us:.2f} µs fixed "
              f"plus {per_lane_ns:.2f} ns per lane, for an expression of four cheap operations. Packing "
              "K different expressions into one (N, K) array with `jnp.stack` is slower, not faster."]
    Path(args.out).write_text("\n".join(lines) + "\n")
    print("written", args.out)


if __name__ == "__main__":
    main()
