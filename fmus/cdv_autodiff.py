"""Exact derivatives by forward-mode automatic differentiation, compiled to straight-line Python.

The controller's virtual commands alpha_i need their time derivatives along the estimated flow
(the exact-derivative lever): D_i = d alpha_{i-1}/dt = L_F alpha_{i-1}, the Lie derivative along
the vector field F of (t, x, controller states, reference), nested (alpha_3 contains L_F alpha_2,
so L_F alpha_3 contains L_F L_F alpha_2). This module replaces the nested finite differences
that did this before (2^(n-2) evaluations per step, first-order truncation error, no
convergence on the 6-step chain) by one mechanism:

1. trace: the controller's generic arithmetic (cdv_chain_core.ChainCore._chain) runs once on
   `Node` objects, which record every operation on a `Tape` (a DAG with hash-consing, so a
   repeated subexpression is one node, and constant folding, so the known model's constants
   and the gains fold away);
2. differentiate: `jvp(tape, node, tangents)` appends the forward-mode tangent of a node for
   given tangents of the leaves; applied to a node that already contains tangents it gives
   the nested (higher) derivatives exactly: the result is again a node on the same tape;
3. compile: `compile_function(tape, leaves, outputs)` writes the nodes the outputs need as one
   straight-line Python function (one assignment per node, in topological order) and compiles
   it with `exec`. It runs on floats with the standard library only (and on any number type
   with +, -, *, /, abs and comparisons, given a matching `exp`, e.g. mpmath's in tests).

No difference step anywhere: the derivatives are exact up to floating-point rounding. The
generated code evaluates the same operations as the generic arithmetic, so its non-derivative
results equal a plain float evaluation bit for bit (folding only combines constants, with the
same IEEE operations).

Unique file name across the project's FMUs (PythonFMU #228).
"""
from __future__ import annotations

import math
from typing import Callable, Iterable, Sequence

# operations: name -> arity. "powc" has one node argument and a constant exponent.
_UNARY = ("neg", "exp", "sin", "cos", "abs", "sign", "sat", "ind", "pos", "step", "powc")
_BINARY = ("add", "sub", "mul", "div")


def _sign(a: float) -> float:
    return 1.0 if a > 0.0 else (-1.0 if a < 0.0 else 0.0)


def _sat(a: float) -> float:
    """Clip to [-1, 1]: the boundary-layer saturation sat(s/Psi) of eq. (76)."""
    return 1.0 if a > 1.0 else (-1.0 if a < -1.0 else a)


def _ind(a: float) -> float:
    """d sat(a)/da: 1 inside (-1, 1), 0 outside."""
    return 1.0 if -1.0 < a < 1.0 else 0.0


def _pos(a: float) -> float:
    """max(0, a), the same value as max(0.0, a) for every float (-0.0 and nan give 0.0): a
    slack cable's tension."""
    return a if a > 0.0 else 0.0


def _step(a: float) -> float:
    """d max(0, a)/da: 1 for a > 0, else 0."""
    return 1.0 if a > 0.0 else 0.0


_FOLD: dict[str, Callable] = {
    "add": lambda a, b: a + b, "sub": lambda a, b: a - b, "mul": lambda a, b: a * b,
    "div": lambda a, b: a / b, "neg": lambda a: -a, "exp": math.exp, "sin": math.sin,
    "cos": math.cos, "abs": abs,
    "sign": _sign, "sat": _sat, "ind": _ind, "pos": _pos, "step": _step,
}


class Tape:
    """A DAG of operations. Node k is ops[k] = (op, args): ("leaf", name), ("const", value),
    (binary op, (i, j)), (unary op, (i,)) or ("powc", (i, exponent))."""

    def __init__(self):
        self.ops: list[tuple] = []
        self._memo: dict[tuple, int] = {}

    def _add(self, key: tuple) -> int:
        k = self._memo.get(key)
        if k is None:
            k = len(self.ops)
            self.ops.append(key)
            self._memo[key] = k
        return k

    def leaf(self, name: str) -> "Node":
        return Node(self, self._add(("leaf", name)))

    def const(self, value: float) -> int:
        v = float(value)
        # -0.0 and 0.0 are one key in a dict (0.0 == -0.0): keep the sign apart
        return self._add(("const", v, math.copysign(1.0, v)))

    def value(self, k: int):
        """The constant value of node k, or None."""
        op = self.ops[k]
        return op[1] if op[0] == "const" else None

    def op(self, name: str, *args) -> int:
        """Node id of op(args), folded and simplified where exact."""
        cv = [self.value(a) for a in args] if name != "powc" else [self.value(args[0])]
        if all(c is not None for c in cv):
            if name == "powc":
                return self.const(cv[0] ** args[1])
            return self.const(_FOLD[name](*cv))
        if name in ("add", "sub", "mul", "div"):
            a, b = args
            ca, cb = cv
            # a negation folds into its user (exact: IEEE rounding is symmetric)
            na = self.ops[a][1][0] if self.ops[a][0] == "neg" else None
            nb = self.ops[b][1][0] if self.ops[b][0] == "neg" else None
            if name == "add" and nb is not None:
                return self.op("sub", a, nb)
            if name == "add" and na is not None:
                return self.op("sub", b, na)
            if name == "sub" and nb is not None:
                return self.op("add", a, nb)
            if name == "mul" and na is not None and (nb is not None or cb is not None):
                return self.op("mul", na, nb if nb is not None else self.const(-cb))
            if name == "mul" and nb is not None and ca is not None:
                return self.op("mul", self.const(-ca), nb)
            if name == "div" and na is not None and cb is not None:
                return self.op("div", na, self.const(-cb))
            if name == "add":
                if ca == 0.0:
                    return b
                if cb == 0.0:
                    return a
                if a > b:           # commutative: one key for a + b and b + a
                    a, b = b, a
            elif name == "sub":
                if cb == 0.0:
                    return a
                if ca == 0.0:
                    return self.op("neg", b)
                if a == b:
                    return self.const(0.0)
            elif name == "mul":
                if ca == 0.0 or cb == 0.0:
                    # 0 * x = 0 for the finite values the controller works with
                    return self.const(0.0)
                if ca == 1.0:
                    return b
                if cb == 1.0:
                    return a
                if ca == -1.0:
                    return self.op("neg", b)
                if cb == -1.0:
                    return self.op("neg", a)
                if a > b:
                    a, b = b, a
            else:  # div
                if ca == 0.0:
                    return self.const(0.0)
                if cb == 1.0:
                    return a
            return self._add((name, (a, b)))
        if name == "neg":
            inner = self.ops[args[0]]
            if inner[0] == "neg":
                return inner[1][0]
        if name == "powc":
            if args[1] == 1.0:
                return args[0]
            return self._add(("powc", (args[0], float(args[1]))))
        return self._add((name, (args[0],)))


class Node:
    """A traced value: arithmetic on it records operations on its tape."""

    __slots__ = ("tape", "k")

    def __init__(self, tape: Tape, k: int):
        self.tape, self.k = tape, k

    def _id(self, other) -> int:
        if isinstance(other, Node):
            return other.k
        return self.tape.const(other)

    def _op(self, name, *args) -> "Node":
        return Node(self.tape, self.tape.op(name, *args))

    def __add__(self, o): return self._op("add", self.k, self._id(o))
    def __radd__(self, o): return self._op("add", self._id(o), self.k)
    def __sub__(self, o): return self._op("sub", self.k, self._id(o))
    def __rsub__(self, o): return self._op("sub", self._id(o), self.k)
    def __mul__(self, o): return self._op("mul", self.k, self._id(o))
    def __rmul__(self, o): return self._op("mul", self._id(o), self.k)
    def __truediv__(self, o): return self._op("div", self.k, self._id(o))
    def __rtruediv__(self, o): return self._op("div", self._id(o), self.k)
    def __neg__(self): return self._op("neg", self.k)
    def __pos__(self): return self
    def __abs__(self): return self._op("abs", self.k)

    def __pow__(self, c):
        if isinstance(c, Node):
            raise TypeError("only constant exponents can be traced")
        if c == 2:
            return self * self
        return self._op("powc", self.k, float(c))

    def __bool__(self):
        raise TypeError("a traced value has no truth value: branch with sat/abs/sign/pos instead")

    __lt__ = __le__ = __gt__ = __ge__ = __bool__


def const_node(tape: Tape, v) -> Node:
    return v if isinstance(v, Node) else Node(tape, tape.const(v))


# --- functions that work on floats and on traced values ----------------------------------

#: exp of other number types (e.g. mpmath.mpf: mpmath.exp), registered by their users
EXP_BY_TYPE: dict[type, Callable] = {}


def exp(v):
    if isinstance(v, Node):
        return v._op("exp", v.k)
    f = EXP_BY_TYPE.get(type(v))
    return math.exp(v) if f is None else f(v)


def sin(v):
    """math.sin, traced on a Node (the plant's uncertainties are sines of the time)."""
    return v._op("sin", v.k) if isinstance(v, Node) else math.sin(v)


def cos(v):
    return v._op("cos", v.k) if isinstance(v, Node) else math.cos(v)


def sat(v):
    """Clip to [-1, 1] (eq. 76's boundary layer on s/Psi)."""
    return v._op("sat", v.k) if isinstance(v, Node) else _sat(v)


def pos(v):
    """max(0, v) (a slack cable cannot push), traced on a Node."""
    return v._op("pos", v.k) if isinstance(v, Node) else _pos(v)


# --- forward mode ------------------------------------------------------------------------

def _reachable(tape: Tape, roots: Iterable[int]) -> list[int]:
    """Ids of the nodes the roots depend on, ascending (a topological order)."""
    seen: set[int] = set()
    stack = list(roots)
    ops = tape.ops
    while stack:
        k = stack.pop()
        if k in seen:
            continue
        seen.add(k)
        op = ops[k]
        if op[0] in ("leaf", "const"):
            continue
        stack.append(op[1][0])
        if op[0] in _BINARY:
            stack.append(op[1][1])
    return sorted(seen)


def jvp(tape: Tape, root: int, tangents: dict[int, int]) -> int:
    """The tangent of node `root` (a node id) when the leaves move with `tangents` (leaf id ->
    tangent node id; leaves not named stand still): sum over paths of partial derivatives,
    i.e. d root/dt along the direction. Returns a node id on the same tape."""
    tan: dict[int, int] = {}
    ops = tape.ops
    for k in _reachable(tape, [root]):
        op = ops[k]
        kind = op[0]
        if kind == "leaf":
            if k in tangents:
                tan[k] = tangents[k]
            continue
        if kind == "const":
            continue
        a = op[1][0]
        ta = tan.get(a)
        if kind in _BINARY:
            b = op[1][1]
            tb = tan.get(b)
            if ta is None and tb is None:
                continue
            z = tape.const(0.0)
            ta = z if ta is None else ta
            tb = z if tb is None else tb
            if kind == "add":
                t = tape.op("add", ta, tb)
            elif kind == "sub":
                t = tape.op("sub", ta, tb)
            elif kind == "mul":
                t = tape.op("add", tape.op("mul", ta, b), tape.op("mul", a, tb))
            else:  # d(a/b) = (da - (a/b) db) / b
                t = tape.op("div", tape.op("sub", ta, tape.op("mul", k, tb)), b)
        else:
            if ta is None or kind in ("sign", "ind", "step"):
                continue
            if kind == "neg":
                t = tape.op("neg", ta)
            elif kind == "exp":
                t = tape.op("mul", k, ta)
            elif kind == "sin":
                t = tape.op("mul", tape.op("cos", a), ta)
            elif kind == "cos":
                t = tape.op("neg", tape.op("mul", tape.op("sin", a), ta))
            elif kind == "abs":
                t = tape.op("mul", tape.op("sign", a), ta)
            elif kind == "sat":
                t = tape.op("mul", tape.op("ind", a), ta)
            elif kind == "pos":
                t = tape.op("mul", tape.op("step", a), ta)
            else:  # powc: d a^c = c a^(c-1) da
                c = op[1][1]
                t = tape.op("mul", tape.op("mul", tape.const(c), tape.op("powc", a, c - 1.0)), ta)
        tan[k] = t
    return tan.get(root, tape.const(0.0))


# --- code generation -------------------------------------------------------------------

#: operations whose code names an argument more than once (a conditional expression): their
#: arguments are always variables, never inlined expressions
_MULTI_USE = ("sign", "sat", "ind", "pos")
#: deepest nesting of inlined expressions (CPython's parser refuses about 200 levels)
_MAX_DEPTH = 40


def _expr(tape: Tape, k: int, name: Callable[[int], str]) -> str:
    op = tape.ops[k]
    kind = op[0]
    if kind in _BINARY:
        a, b = name(op[1][0]), name(op[1][1])
        return f"{a} {dict(add='+', sub='-', mul='*', div='/')[kind]} {b}"
    a = name(op[1][0])
    if kind == "neg":
        return f"-{a}"
    if kind == "exp":
        return f"_exp({a})"
    if kind == "sin":
        return f"_sin({a})"
    if kind == "cos":
        return f"_cos({a})"
    if kind == "abs":
        return f"abs({a})"
    if kind == "sign":
        return f"(1.0 if {a} > 0.0 else (-1.0 if {a} < 0.0 else 0.0))"
    if kind == "sat":
        return f"(1.0 if {a} > 1.0 else (-1.0 if {a} < -1.0 else {a}))"
    if kind == "ind":
        return f"(1.0 if -1.0 < {a} < 1.0 else 0.0)"
    if kind == "pos":
        return f"({a} if {a} > 0.0 else 0.0)"
    if kind == "step":
        return f"(1.0 if {a} > 0.0 else 0.0)"
    if kind == "powc":
        return f"{a} ** {op[1][1]!r}"
    raise ValueError(f"unknown operation {kind}")


def generate_source(tape: Tape, leaves: Sequence[Node], outputs: Sequence, fname: str = "f") -> str:
    """Python source of `def fname(inputs): ... return (outputs...)`, where inputs is a sequence
    of the leaf values in the order of `leaves`.

    A node used once (by one other node, not an output) is written into its user's expression
    in parentheses instead of a variable of its own: the same operations on the same operands
    (so the same values bit for bit), fewer loads and stores."""
    out_ids = [o.k if isinstance(o, Node) else tape.const(o) for o in outputs]
    leaf_pos = {leaf.k: j for j, leaf in enumerate(leaves)}
    order = _reachable(tape, out_ids)
    ops = tape.ops
    uses: dict[int, int] = {}
    for k in order:
        op = ops[k]
        if op[0] in ("leaf", "const"):
            continue
        args = op[1][:2] if op[0] in _BINARY else op[1][:1]
        for a in args:
            # an argument of a conditional expression is named more than once: keep a variable
            uses[a] = uses.get(a, 0) + (2 if op[0] in _MULTI_USE else 1)
    for k in out_ids:
        uses[k] = uses.get(k, 0) + 2
    inline: dict[int, tuple[str, int]] = {}   # node -> (expression, nesting depth)

    def name(k: int) -> str:
        op = ops[k]
        if op[0] == "const":
            v = op[1]
            return f"({v!r})" if v < 0.0 or (v == 0.0 and op[2] < 0.0) else repr(v)
        e = inline.get(k)
        return f"v{k}" if e is None else e[0]

    lines = [f"def {fname}(inputs):"]
    used_leaves = [k for k in order if ops[k][0] == "leaf"]
    for k in used_leaves:
        if k not in leaf_pos:
            raise ValueError(f"leaf {ops[k][1]} is not among the inputs")
    # the inputs unpacked at once (one UNPACK_SEQUENCE instead of a subscript per leaf);
    # an input no output needs is bound to `_`
    used = set(used_leaves)
    if leaves:
        targets = ", ".join(f"v{leaf.k}" if leaf.k in used else "_" for leaf in leaves)
        lines.append(f"    {targets}, = inputs")
    for k in order:
        op = ops[k]
        if op[0] in ("leaf", "const"):
            continue
        expr = _expr(tape, k, name)
        args = op[1][:2] if op[0] in _BINARY else op[1][:1]
        depth = 1 + max((inline[a][1] for a in args if a in inline), default=0)
        if uses.get(k, 0) == 1 and depth < _MAX_DEPTH:
            inline[k] = (f"({expr})", depth)
        else:
            lines.append(f"    v{k} = {expr}")
    lines.append("    return (" + "".join(f"{name(k)}, " for k in out_ids) + ")")
    return "\n".join(lines) + "\n"


def compile_function(tape: Tape, leaves: Sequence[Node], outputs: Sequence,
                     exp_fn: Callable = math.exp, fname: str = "f") -> Callable:
    """The compiled straight-line function of `generate_source`; `exp_fn` is the exponential
    it calls (math.exp; another number type's exp for a high-precision check)."""
    src = generate_source(tape, leaves, outputs, fname)
    ns: dict = {"_exp": exp_fn, "_sin": math.sin, "_cos": math.cos}
    exec(compile(src, f"<cdv_autodiff {fname}>", "exec"), ns)
    fn = ns[fname]
    fn.source = src
    out_ids = [o.k if isinstance(o, Node) else tape.const(o) for o in outputs]
    fn.n_ops = len([k for k in _reachable(tape, out_ids) if tape.ops[k][0] not in ("leaf", "const")])
    return fn
