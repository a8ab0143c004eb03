"""Time-varying formation references ``h_i(t)`` and their exact derivatives ``h_i'(t)``.

Two kinds: the paper's rotating polygon (Section 4), and component-wise expressions of ``t``
read from a mission file. Expressions are parsed into a small expression tree (never Python
``eval``) and differentiated symbolically, so ``h'`` is exact.
"""

from __future__ import annotations

import ast
import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "Formation", "RotatingPolygon", "ExpressionFormation", "Expr", "parse_expression",
    "ExpressionError", "FormationSet", "check_bounded",
    "MAX_EXPRESSION_CHARS", "MAX_EXPRESSION_DEPTH", "MAX_EXPRESSION_NODES",
]

MAX_EXPRESSION_CHARS = 1000
"""Longest expression text, characters (Python's parser needs memory in the nesting depth)."""
MAX_EXPRESSION_DEPTH = 32
"""Deepest expression tree (the tree is built and differentiated recursively)."""
MAX_EXPRESSION_NODES = 256
"""Most nodes of an expression tree (each sample evaluates every node of ``h`` and ``h'``)."""


class ExpressionError(ValueError):
    """An expression that is not a safe, differentiable function of ``t``."""


# ---------------------------------------------------------------------------- expressions

class Expr:
    """A node of a differentiable expression of ``t``."""

    def __call__(self, t):  # pragma: no cover - abstract
        raise NotImplementedError

    def diff(self) -> Expr:  # pragma: no cover - abstract
        raise NotImplementedError


@dataclass(frozen=True)
class _Const(Expr):
    value: float

    def __call__(self, t):
        return self.value + 0.0 * np.asarray(t, dtype=float)

    def diff(self):
        return _Const(0.0)


@dataclass(frozen=True)
class _T(Expr):
    def __call__(self, t):
        return np.asarray(t, dtype=float)

    def diff(self):
        return _Const(1.0)


@dataclass(frozen=True)
class _Bin(Expr):
    op: str
    a: Expr
    b: Expr

    def __call__(self, t):
        x, y = self.a(t), self.b(t)
        if self.op == "+":
            return x + y
        if self.op == "-":
            return x - y
        if self.op == "*":
            return x * y
        if self.op == "/":
            return x / y
        return np.power(x, y)

    def diff(self):
        a, b, da, db = self.a, self.b, self.a.diff(), self.b.diff()
        if self.op in "+-":
            return _Bin(self.op, da, db)
        if self.op == "*":
            return _Bin("+", _Bin("*", da, b), _Bin("*", a, db))
        if self.op == "/":
            return _Bin("/", _Bin("-", _Bin("*", da, b), _Bin("*", a, db)), _Bin("*", b, b))
        if isinstance(b, _Const):  # d(a^c) = c a^(c-1) a'
            return _Bin("*", _Bin("*", _Const(b.value), _Bin("**", a, _Const(b.value - 1))), da)
        # d(a^b) = a^b (b' ln a + b a'/a)
        return _Bin("*", self, _Bin("+", _Bin("*", db, _Fn("log", a)), _Bin("/", _Bin("*", b, da), a)))


_FUNCS = {
    "sin": np.sin, "cos": np.cos, "tan": np.tan, "exp": np.exp, "log": np.log,
    "sqrt": np.sqrt, "tanh": np.tanh, "sinh": np.sinh, "cosh": np.cosh, "atan": np.arctan,
}


@dataclass(frozen=True)
class _Fn(Expr):
    name: str
    a: Expr

    def __call__(self, t):
        return _FUNCS[self.name](self.a(t))

    def diff(self):
        a, da = self.a, self.a.diff()
        outer = {
            "sin": lambda: _Fn("cos", a),
            "cos": lambda: _Bin("-", _Const(0.0), _Fn("sin", a)),
            "tan": lambda: _Bin("+", _Const(1.0), _Bin("*", _Fn("tan", a), _Fn("tan", a))),
            "exp": lambda: _Fn("exp", a),
            "log": lambda: _Bin("/", _Const(1.0), a),
            "sqrt": lambda: _Bin("/", _Const(0.5), _Fn("sqrt", a)),
            "tanh": lambda: _Bin("-", _Const(1.0), _Bin("*", _Fn("tanh", a), _Fn("tanh", a))),
            "sinh": lambda: _Fn("cosh", a),
            "cosh": lambda: _Fn("sinh", a),
            "atan": lambda: _Bin("/", _Const(1.0), _Bin("+", _Const(1.0), _Bin("*", a, a))),
        }[self.name]()
        return _Bin("*", outer, da)


_BINOPS = {ast.Add: "+", ast.Sub: "-", ast.Mult: "*", ast.Div: "/", ast.Pow: "**"}
_NAMES = {"pi": math.pi, "e": math.e, "tau": 2 * math.pi}


def _quote(text: str) -> str:
    return repr(text) if len(text) <= 60 else f"{text[:40]!r}... ({len(text)} characters)"


def _check_size(tree: ast.AST, text: str) -> None:
    """Bound the tree's depth and node count without recursing (the builder below recurses)."""
    stack, nodes = [(tree, 1)], 0
    while stack:
        node, depth = stack.pop()
        nodes += 1
        if depth > MAX_EXPRESSION_DEPTH:
            raise ExpressionError(f"{_quote(text)} is nested deeper than {MAX_EXPRESSION_DEPTH} levels")
        if nodes > MAX_EXPRESSION_NODES:
            raise ExpressionError(f"{_quote(text)} has more than {MAX_EXPRESSION_NODES} nodes")
        stack.extend((child, depth + 1) for child in ast.iter_child_nodes(node))


def parse_expression(text: str, constants: dict[str, float] | None = None) -> Expr:
    """Parse ``text`` (numbers, ``t``, ``pi``, ``e``, named constants, ``+ - * / **``, and
    sin cos tan exp log sqrt tanh sinh cosh atan) into a differentiable :class:`Expr`.

    At most :data:`MAX_EXPRESSION_CHARS` characters, :data:`MAX_EXPRESSION_DEPTH` levels and
    :data:`MAX_EXPRESSION_NODES` nodes; numbers finite and of magnitude below ``1e300``.

    Raises
    ------
    ExpressionError
        Anything else: attribute access, other names or calls, comparisons, too long or too
        deep an expression, a number out of range, ...
    """
    if not isinstance(text, str):
        raise ExpressionError(f"expected an expression (a string), got {type(text).__name__}")
    if len(text) > MAX_EXPRESSION_CHARS:
        raise ExpressionError(f"{_quote(text)} is longer than {MAX_EXPRESSION_CHARS} characters")
    consts = dict(_NAMES, **(constants or {}))
    try:
        tree = ast.parse(text, mode="eval")
    except SyntaxError as e:
        raise ExpressionError(f"cannot parse {_quote(text)}: {e.msg}") from None
    except (ValueError, MemoryError, RecursionError):  # null bytes; the parser's own stack
        raise ExpressionError(f"cannot parse {_quote(text)}") from None
    _check_size(tree, text)

    def build(node) -> Expr:
        if isinstance(node, ast.Constant) and isinstance(node.value, int | float) \
                and not isinstance(node.value, bool):
            if not abs(node.value) < 1e300:  # also refuses inf and nan; an int never hits float()
                raise ExpressionError(f"number out of range in {_quote(text)}")
            return _Const(float(node.value))
        if isinstance(node, ast.Name):
            if node.id == "t":
                return _T()
            if node.id in consts:
                return _Const(float(consts[node.id]))
            raise ExpressionError(f"unknown name {_quote(node.id)} in {_quote(text)} (only t, pi, e, tau)")
        if isinstance(node, ast.BinOp) and type(node.op) in _BINOPS:
            return _Bin(_BINOPS[type(node.op)], build(node.left), build(node.right))
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub | ast.UAdd):
            inner = build(node.operand)
            return inner if isinstance(node.op, ast.UAdd) else _Bin("-", _Const(0.0), inner)
        if (isinstance(node, ast.Call) and isinstance(node.func, ast.Name)
                and node.func.id in _FUNCS and len(node.args) == 1 and not node.keywords):
            return _Fn(node.func.id, build(node.args[0]))
        raise ExpressionError(f"{_quote(ast.unparse(node))} is not allowed in {_quote(text)}")

    return build(tree.body)


def check_bounded(formation: Formation, horizon_s: float, bound: float, samples: int = 4001) -> None:
    """Refuse a formation whose ``h`` or ``h'`` is not finite, or exceeds ``bound`` in
    magnitude, anywhere on the grid Eq. (6) is checked on (``samples`` points on ``[0, horizon_s]``).

    Raises
    ------
    ExpressionError
        Naming the component (``h[k]`` or ``h'[k]``), the value and the first time it fails.
    """
    ts = np.linspace(0.0, horizon_s, samples)
    with np.errstate(all="ignore"):  # t**t, log(t), 1/t: the values are checked just below
        values = [np.asarray(v, dtype=float).reshape(formation.n0, -1) + np.zeros((1, samples))
                  for v in (formation.h(ts), formation.hdot(ts))]
    bad = [~(np.abs(v) <= bound) for v in values]  # NaN compares false: bad
    when = [np.flatnonzero(b.any(axis=0)) for b in bad]
    if any(w.size for w in when):
        d = min((w[0], d) for d, w in enumerate(when) if w.size)[1]  # the earliest, h before h'
        k = int(when[d][0])
        i = int(np.flatnonzero(bad[d][:, k])[0])
        v = values[d][i, k]
        what = "is not finite" if not np.isfinite(v) else f"= {v:.3g} exceeds ±{bound:g}"
        name = ("h", "h'")[d]
        raise ExpressionError(f"{name}[{i}] {what} at t = {ts[k]:.4g} s")


# ---------------------------------------------------------------------------- formations

class Formation:
    """``h_i(t)`` in the leader's state space and its exact derivative."""

    n0: int

    def h(self, t: float) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def hdot(self, t: float) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError


@dataclass(frozen=True)
class RotatingPolygon(Formation):
    """The paper's rotating polygon (Section 4) for the leader state ``[p_n, v_n, p_e, v_e]``.

    ``φ = ω t + φ_k``; ``h = [r sin φ, r ω cos φ, r cos φ, −r ω sin φ]``, so that with ``ω = 1``
    it is the paper's ``[r sin φ, r cos φ, r cos φ, −r sin φ]``.
    """

    radius_m: float
    phase_rad: float
    rate_rad_s: float = 1.0
    n0: int = 4

    def h(self, t):
        r, w = self.radius_m, self.rate_rad_s
        phi = w * t + self.phase_rad
        s, c = np.sin(phi), np.cos(phi)
        return np.array([r * s, r * w * c, r * c, -r * w * s])

    def hdot(self, t):
        r, w = self.radius_m, self.rate_rad_s
        phi = w * t + self.phase_rad
        s, c = np.sin(phi), np.cos(phi)
        return np.array([r * w * c, -r * w * w * s, -r * w * s, -r * w * w * c])


@dataclass(frozen=True, eq=False)
class ExpressionFormation(Formation):
    """One expression of ``t`` per component of ``h_i``, differentiated symbolically."""

    texts: tuple[str, ...]
    exprs: tuple[Expr, ...]
    dexprs: tuple[Expr, ...]

    @classmethod
    def parse(cls, texts, constants=None) -> ExpressionFormation:
        exprs = tuple(parse_expression(s, constants) for s in texts)
        return cls(tuple(texts), exprs, tuple(e.diff() for e in exprs))

    @property
    def n0(self) -> int:  # type: ignore[override]
        return len(self.exprs)

    def h(self, t):
        return np.array([e(t) for e in self.exprs], dtype=float)

    def hdot(self, t):
        return np.array([e(t) for e in self.dexprs], dtype=float)


class FormationSet:
    """``h`` and ``h'`` of all followers at once, shape ``(M, n0)``.

    Rotating polygons (the common case, and the one that scales to large swarms) are
    evaluated as arrays; other formations one by one.
    """

    def __init__(self, formations: list[Formation]):
        self.formations = list(formations)
        self.M = len(formations)
        self.n0 = formations[0].n0 if formations else 0
        poly = [k for k, f in enumerate(formations) if isinstance(f, RotatingPolygon)]
        self._poly = np.array(poly, dtype=int)
        self._all_poly = poly == list(range(self.M)) and self.M > 0
        self._r = np.array([formations[k].radius_m for k in poly])
        self._w = np.array([formations[k].rate_rad_s for k in poly])
        self._ph = np.array([formations[k].phase_rad for k in poly])
        self._nw = -self._w
        self._nww = self._nw * self._w
        self._other = [k for k in range(self.M) if k not in set(poly)]

    def _polygons(self, t: np.ndarray) -> np.ndarray:
        """``[h, h']`` of the rotating polygons, ``t.shape + (len(poly), 8)``."""
        out = np.empty(t.shape + (self._poly.size, 8))
        phi = self._w * t[..., None] + self._ph
        s, c = np.sin(phi), np.cos(phi)
        rs = np.multiply(self._r, s, out=out[..., 0])
        rc = np.multiply(self._r, c, out=out[..., 2])
        out[..., 4] = np.multiply(self._w, rc, out=out[..., 1])  # w r cos φ
        out[..., 6] = np.multiply(self._nw, rs, out=out[..., 3])  # −w r sin φ
        np.multiply(self._nww, rs, out=out[..., 5])
        np.multiply(self._nww, rc, out=out[..., 7])
        return out

    def stacked(self, t) -> np.ndarray:
        """``[h, h']`` side by side, ``(M, 2 n0)`` at time ``t`` or ``(len(t), M, 2 n0)``."""
        t = np.asarray(t, dtype=float)
        if self._all_poly:
            return self._polygons(t)
        h, hd = self.both(t)
        return np.concatenate([h, hd], axis=-1)

    def both(self, t) -> tuple[np.ndarray, np.ndarray]:
        """``(h, h')`` at time ``t``, each ``(M, n0)``; for a 1-D array of times, each
        ``(len(t), M, n0)`` (row ``k`` is the value at ``t[k]``)."""
        t = np.asarray(t, dtype=float)
        if t.ndim > 1:
            raise ValueError(f"t must be a scalar or a 1-D array, got shape {t.shape}")
        if self._all_poly:
            out = self._polygons(t)
            return out[..., :4], out[..., 4:]
        lead = t.shape  # () or (T,)
        h = np.empty(lead + (self.M, self.n0))
        hd = np.empty(lead + (self.M, self.n0))
        if self._poly.size:
            out = self._polygons(t)
            h[..., self._poly, :] = out[..., :4]
            hd[..., self._poly, :] = out[..., 4:]
        for k in self._other:
            f = self.formations[k]
            if t.ndim == 0:
                h[k], hd[k] = f.h(t), f.hdot(t)
            else:
                h[:, k] = np.asarray(f.h(t), dtype=float).reshape(self.n0, -1).T
                hd[:, k] = np.asarray(f.hdot(t), dtype=float).reshape(self.n0, -1).T
        return h, hd
