"""Would native code for the compiled functions meet issue 10's 2 x goal? A probe, not a product.

Every straight-line function that cdv_autodiff compiles (the chain, the estimator's prediction,
the plant's RK4 step, the observer model, ...) is also written as C from the same tape (the
same IEEE operations in the same order: `-O2 -ffp-contract=off`, libm's exp, sin and cos, as
CPython's math module calls them), compiled with the machine's C compiler and called through
ctypes with preallocated arrays. The models then run as in the FMUs, with only those functions
native, and the steady in-process step of plant + controller (docs/tools/steady_breakdown.py's
--plain) is timed against the interpreted one, alternately, in fresh processes. The recorded u
of the first 3000 steps (the transient and more) must be the same bits in both.

    python docs/tools/native_probe.py [--controller IBTSMC] [--repeat 5] [--steps 6000]

Needs a C compiler (cc); the FMUs never do this: the chain is traced per parameter set when
the FMU initializes, so its C would have to be compiled on the importing machine.
"""
from __future__ import annotations

import argparse
import ctypes
import hashlib
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
_C_OPS = {"add": "+", "sub": "-", "mul": "*", "div": "/"}
#: cdv_autodiff's one-argument operations in C (its _expr writes the same in Python)
_C_UNARY = {"neg": "-{a}", "exp": "exp({a})", "sin": "sin({a})", "cos": "cos({a})",
            "abs": "fabs({a})", "sign": "({a} > 0.0 ? 1.0 : ({a} < 0.0 ? -1.0 : 0.0))",
            "sat": "({a} > 1.0 ? 1.0 : ({a} < -1.0 ? -1.0 : {a}))",
            "ind": "((-1.0 < {a} && {a} < 1.0) ? 1.0 : 0.0)", "pos": "({a} > 0.0 ? {a} : 0.0)",
            "step": "({a} > 0.0 ? 1.0 : 0.0)"}


def c_source(tape, leaves, outputs, fname: str, ad) -> tuple[str, int, int]:
    """(C source of `void fname(const double *in, double *out)`, inputs, outputs)."""
    out_ids = [o.k if isinstance(o, ad.Node) else tape.const(o) for o in outputs]
    leaf_pos = {leaf.k: j for j, leaf in enumerate(leaves)}
    ops = tape.ops

    def name(k):
        op = ops[k]
        if op[0] == "const":
            v = op[1]
            if not math.isfinite(v):
                raise ValueError(f"constant {v}")
            return f"({float(v)!r})" if (v < 0.0 or (v == 0.0 and op[2] < 0.0)) else repr(float(v))
        return f"v{k}"

    lines = ["#include <math.h>", f"void {fname}(const double *in, double *out) {{"]
    for k in ad._reachable(tape, out_ids):
        op = ops[k]
        kind = op[0]
        if kind == "const":
            continue
        if kind == "leaf":
            lines.append(f"  const double v{k} = in[{leaf_pos[k]}];")
            continue
        a = name(op[1][0])
        if kind in _C_OPS:
            e = f"{a} {_C_OPS[kind]} {name(op[1][1])}"
        elif kind == "powc":
            e = f"pow({a}, {float(op[1][1])!r})"
        elif kind in _C_UNARY:
            e = _C_UNARY[kind].format(a=a)
        else:
            raise ValueError(f"unknown operation {kind}")
        lines.append(f"  const double v{k} = {e};")
    for i, k in enumerate(out_ids):
        lines.append(f"  out[{i}] = {name(k)};")
    lines.append("}")
    return "\n".join(lines) + "\n", len(leaves), len(out_ids)


def native(src: str, fname: str, n_in: int, n_out: int, cache: Path):
    """The C function compiled (cached by its source) and wrapped as f(inputs) -> list."""
    key = hashlib.sha256(src.encode()).hexdigest()[:16]
    so = cache / f"{fname}_{key}.so"
    if not so.exists():
        c = cache / f"{fname}_{key}.c"
        c.write_text(src)
        subprocess.run(["cc", "-O2", "-ffp-contract=off", "-fno-fast-math", "-shared", "-fPIC",
                        "-o", str(so), str(c), "-lm"], check=True)
    cf = getattr(ctypes.CDLL(str(so)), fname)
    cf.restype = None
    cf.argtypes = [ctypes.c_void_p, ctypes.c_void_p]
    inbuf, outbuf = (ctypes.c_double * n_in)(), (ctypes.c_double * n_out)()
    pin, pout = ctypes.addressof(inbuf), ctypes.addressof(outbuf)

    def f(inputs):
        inbuf[:] = inputs
        cf(pin, pout)
        return outbuf[:]
    return f


def install(cache: Path) -> None:
    """Make every cdv_autodiff module loaded so far, and the package's, compile to C too."""
    import importlib
    mods = [importlib.import_module("cdvsim.fmus.cdv_autodiff")]
    mods += [m for n, m in list(sys.modules.items()) if n.endswith("cdv_autodiff") and m not in mods]
    for ad in mods:
        original = ad.compile_function

        def compile_function(tape, leaves, outputs, exp_fn=math.exp, fname="f",
                             _orig=original, _ad=ad):
            fn = _orig(tape, leaves, outputs, exp_fn, fname)
            if exp_fn is not math.exp:   # (a high-precision check's number type: keep Python)
                return fn
            src, n_in, n_out = c_source(tape, leaves, outputs, fname, _ad)
            f = native(src, fname, n_in, n_out, cache)
            f.source, f.n_ops = fn.source, fn.n_ops
            return f
        ad.compile_function = compile_function


CHILD = r"""
import json, sys
sys.path.insert(0, sys.argv[1])
import native_probe, steady_breakdown as sb
from pathlib import Path
if sys.argv[2] == "native":
    native_probe.install(Path(sys.argv[3]))
P, C, run = sb.steady_pair(sys.argv[4], 0)
us = []
for _ in range(int(sys.argv[6])):
    run(1)
    us.append(C.ctrl._u_last)
run(max(0, int(sys.argv[7]) - int(sys.argv[6])))
blocks = sb.block_times(run, int(sys.argv[5]))
print(json.dumps({"median_us": blocks[3], "u": [v.hex() for v in us]}))
"""


def step_us(kind: str, controller: str, steps: int, cache: Path, check: int = 3000,
            warmup: int = 3000) -> dict:
    """In a fresh process, `kind` "python" or "native": {"median_us": the steady step's median
    over 7 blocks of steps / 3 after `warmup` steps, "u": the first `check` u, as hex}."""
    r = subprocess.run([sys.executable, "-c", CHILD, str(HERE), kind, str(cache), controller,
                        str(steps), str(check), str(warmup)], capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(r.stderr.strip().splitlines()[-1] if r.stderr.strip() else "failed")
    return json.loads(r.stdout.strip().splitlines()[-1])


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controller", default="IBTSMC")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--steps", type=int, default=6000)
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="cdvsim_native_") as tmp:
        cache = Path(tmp)
        rows = {"interpreted": [], "native compiled functions": []}
        same = None
        for _ in range(max(1, a.repeat)):
            py = step_us("python", a.controller, a.steps, cache)
            nat = step_us("native", a.controller, a.steps, cache)
            same = py["u"] == nat["u"] if same is None else same and py["u"] == nat["u"]
            rows["interpreted"].append(py["median_us"])
            rows["native compiled functions"].append(nat["median_us"])
        print(f"u of the first 3000 steps (3 s of Case 1) the same bits: {same}"
              f" ({len(list(cache.glob('*.so')))} functions in C, {os.cpu_count()} cores)")
        for k, v in rows.items():
            print(f"| {k} | {statistics.median(v):.1f} us | {min(v):.1f}-{max(v):.1f} |")


if __name__ == "__main__":
    main()
