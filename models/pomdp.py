"""The POMDP container, product-space helpers and the Cassandra `.pomdp` text format.

Conventions (as in `inference/planning`):

- `T[a, s, s'] = T(s' | s, a)`, shape `[A, S, S]`;
- `E[s', o] = E(o | s')` or `E[a, s', o] = E(o | s', a)`: the observation of the state just
  entered, under the action that led there (Cassandra's `O:`). In the paper's observe-first
  convention the first observation `o_1 ~ E(. | s_1)` has no previous action: a 2-D `E` is used
  directly, a 3-D `E` uses `E[first_obs_action]` (a field, default 0);
- `R[s, a]`, shape `[S, A]`, the expected reward earned when acting `a` in `s`;
- `b0[s]`, the distribution of the first state.

`POMDP` is a frozen dataclass registered as a JAX pytree (the arrays are leaves, names and
`first_obs_action` are static), so `dataclasses.replace(pomdp, T=T_traced)` inside `jax.grad`
works: validation runs on construction whenever the arrays are concrete and is skipped for
tracers (and for pytree unflattening).

Product space `S = S_D x S_R x S_E` (driver behaviour, lane, environment), flattened as
`s = (d * num_lanes + lane) * num_env + env`, the order the testbed and the PAC module use.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Sequence

import jax
import numpy as np

from models.validation import check_finite, check_stochastic, is_concrete

# Rows of stochastic matrices must sum to one within this tolerance (float32 sums of ~100
# entries drift by ~1e-6; looser than that would hide real errors).
ROW_SUM_TOL = 1e-5

__all__ = [
    "POMDP",
    "ROW_SUM_TOL",
    "from_cassandra",
    "product_observation",
    "product_space_names",
    "product_state_index",
    "product_state_split",
    "relabel_product_states",
    "tiger",
    "to_cassandra",
]


@dataclasses.dataclass(frozen=True, eq=False)  # arrays: equality by identity
class POMDP:
    """A finite POMDP `(S, A, O, T, E, R, b0)`.

    Attributes:
      T: `[A, S, S]`, `T[a, s, s'] = T(s'|s, a)`.
      E: `[S, O]` or `[A, S, O]`, observation of the state just entered (under the previous
        action when 3-D).
      R: `[S, A]` rewards.
      b0: `[S]` initial state distribution.
      state_names, action_names, obs_names: optional tuples of strings.
      first_obs_action: which `E[a]` draws the first observation in the observe-first
        convention when `E` is 3-D (ignored for 2-D `E`).
    """

    T: object
    E: object
    R: object
    b0: object
    state_names: tuple | None = None
    action_names: tuple | None = None
    obs_names: tuple | None = None
    first_obs_action: int = 0

    def __post_init__(self):
        # Lists become arrays; traced arrays pass through unvalidated (see module docstring).
        for field in ("T", "E", "R", "b0"):
            value = getattr(self, field)
            if not hasattr(value, "shape"):
                object.__setattr__(self, field, np.asarray(value, dtype=float))
        for field in ("state_names", "action_names", "obs_names"):
            value = getattr(self, field)
            if value is not None:
                object.__setattr__(self, field, tuple(str(v) for v in value))
        if is_concrete(*(getattr(self, f) for f in ("T", "E", "R", "b0"))):
            self.validate()

    # -- validation -----------------------------------------------------------------------
    def validate(self, *, tol: float = ROW_SUM_TOL) -> None:
        """Raise ValueError naming the array and index of the first inconsistency."""
        T, E, R, b0 = (np.asarray(getattr(self, f)) for f in ("T", "E", "R", "b0"))
        if T.ndim != 3 or T.shape[1] != T.shape[2]:
            raise ValueError(f"T must have shape [A, S, S], got {T.shape}")
        A, S = T.shape[0], T.shape[1]
        if A < 1 or S < 1:
            raise ValueError(f"T must have at least one action and one state, got {T.shape}")
        if E.ndim == 2:
            if E.shape[0] != S:
                raise ValueError(f"E must have shape [S={S}, O], got {E.shape}")
        elif E.ndim == 3:
            if E.shape[:2] != (A, S):
                raise ValueError(f"E must have shape [A={A}, S={S}, O], got {E.shape}")
        else:
            raise ValueError(f"E must have shape [S, O] or [A, S, O], got {E.shape}")
        if E.shape[-1] < 1:
            raise ValueError("E must have at least one observation")
        if R.shape != (S, A):
            raise ValueError(f"R must have shape [S={S}, A={A}], got {R.shape}")
        if b0.shape != (S,):
            raise ValueError(f"b0 must have shape [S={S}], got {b0.shape}")
        check_finite("R", R)
        check_stochastic("T", T, ("a", "s"), tol)
        check_stochastic("E", E, ("a", "s") if E.ndim == 3 else ("s",), tol)
        check_stochastic("b0", b0[None], ("row",), tol)
        for field, n in (("state_names", S), ("action_names", A), ("obs_names", E.shape[-1])):
            names = getattr(self, field)
            if names is not None:
                if len(names) != n:
                    raise ValueError(f"{field} must have {n} entries, got {len(names)}")
                if len(set(names)) != n:
                    raise ValueError(f"{field} must be distinct, got {names}")
        if not 0 <= int(self.first_obs_action) < A:
            raise ValueError(f"first_obs_action must be in [0, {A}), got {self.first_obs_action}")

    # -- sizes and derived arrays ---------------------------------------------------------
    @property
    def num_states(self) -> int:
        """S."""
        return int(self.T.shape[1])

    @property
    def num_actions(self) -> int:
        """A."""
        return int(self.T.shape[0])

    @property
    def num_obs(self) -> int:
        """O."""
        return int(self.E.shape[-1])

    @property
    def reward_max(self) -> float:
        """`max |R(s, a)|`, the paper's R_max."""
        return float(np.max(np.abs(np.asarray(self.R))))

    def observation_tensor(self):
        """`E[A, S, O]` (a 2-D `E` broadcast over actions); numpy in, numpy out."""
        xp = np if isinstance(self.E, np.ndarray) else jax.numpy
        if self.E.ndim == 2:
            return xp.broadcast_to(self.E, (self.num_actions,) + self.E.shape)
        return self.E

    def first_observation_matrix(self):
        """`E1[S, O]`, the distribution of `o_1` given `s_1` (observe-first convention)."""
        return self.E if self.E.ndim == 2 else self.E[self.first_obs_action]


def _flatten(p: POMDP):
    return (p.T, p.E, p.R, p.b0), (p.state_names, p.action_names, p.obs_names, p.first_obs_action)


def _unflatten(aux, children):
    obj = object.__new__(POMDP)  # no validation: leaves may be tracers or sentinels
    for name, value in zip(("T", "E", "R", "b0"), children):
        object.__setattr__(obj, name, value)
    for name, value in zip(("state_names", "action_names", "obs_names", "first_obs_action"), aux):
        object.__setattr__(obj, name, value)
    return obj


jax.tree_util.register_pytree_node(POMDP, _flatten, _unflatten)


# ---------------------------------------------------------------------------------------------
# Product space S_D x S_R x S_E
# ---------------------------------------------------------------------------------------------
def product_state_index(d, lane, env, num_lanes: int, num_env: int):
    """Flat index `(d * num_lanes + lane) * num_env + env` (works on ints and arrays)."""
    return (d * num_lanes + lane) * num_env + env


def product_state_split(s, num_lanes: int, num_env: int):
    """Inverse of `product_state_index`: `s -> (d, lane, env)`."""
    env = s % num_env
    lane = (s // num_env) % num_lanes
    d = s // (num_env * num_lanes)
    return d, lane, env


def relabel_product_states(T, labels, num_lanes: int, num_env: int):
    """`T[A, S, S]` re-indexed to a product space whose driver index d means `labels[d]`.

    Used to compare a learned model (driver states = learned states) with the true one (driver
    states = behaviours): entry `[a, s, s']` of the result is `T[a, f(s), f(s')]` with
    `f(d, lane, env) = (labels[d], lane, env)`.
    """
    labels = np.asarray(labels)
    d, lane, env = product_state_split(np.arange(len(labels) * num_lanes * num_env), num_lanes,
                                       num_env)
    index = product_state_index(labels[d], lane, env, num_lanes, num_env)
    return T[:, index][:, :, index]


def product_space_names(driver_names: Sequence[str], lane_names, env_names) -> tuple:
    """Names of the flat product states, e.g. `"phone|lane3|front"`.

    `lane_names` / `env_names` may be sequences of names or counts (then `lane0..`, `env0..`).
    """
    lanes = [f"lane{i}" for i in range(lane_names)] if isinstance(lane_names, int) else lane_names
    envs = [f"env{i}" for i in range(env_names)] if isinstance(env_names, int) else env_names
    return tuple(f"{d}|{lane}|{env}" for d in driver_names for lane in lanes for env in envs)


def product_observation(E_D, num_lanes: int, num_env: int) -> np.ndarray:
    """Observation matrix on `S = S_D x S_R x S_E` with lane and environment observed exactly.

    Args:
      E_D: `[S_D, O_D]` (or `[A, S_D, O_D]`) confusion matrix of the driver behaviour.

    Returns:
      `[S, O]` (or `[A, S, O]`) with `O = O_D x S_R x S_E` flattened like the states,
      `E[(d, l, e), (od, l', e')] = E_D[d, od] [l == l'] [e == e']`.
    """
    E_D = np.asarray(E_D)
    if E_D.ndim not in (2, 3):
        raise ValueError(f"E_D must have shape [S_D, O_D] or [A, S_D, O_D], got {E_D.shape}")
    eye = np.eye(num_lanes * num_env, dtype=E_D.dtype)
    # kron(E_D, I) has index ((d, (l,e)), (od, (l',e'))) which is exactly the flat order.
    if E_D.ndim == 2:
        return np.kron(E_D, eye)
    return np.stack([np.kron(e, eye) for e in E_D])


# ---------------------------------------------------------------------------------------------
# Cassandra .pomdp format
# ---------------------------------------------------------------------------------------------
_KEYWORDS = ("discount", "values", "states", "actions", "observations", "start", "T", "O", "R")
_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_\-.]*$")


def _fmt(x: float) -> str:
    return repr(float(x))  # shortest string that round-trips exactly


def _names_line(key: str, names, n: int) -> str:
    reserved = set(_KEYWORDS) | {"uniform", "identity", "reset", "include", "exclude"}
    if names is not None and all(_NAME_RE.match(v) and v not in reserved for v in names):
        return f"{key}: " + " ".join(names)
    return f"{key}: {n}"


def to_cassandra(pomdp: POMDP, *, discount: float = 1.0, values: str = "reward") -> str:
    """Write `pomdp` in Cassandra's `.pomdp` format (as pomdp-solve reads it).

    Names are written when they are valid identifiers, counts otherwise. `values="cost"` writes
    `-R`. `first_obs_action` has no counterpart in the format and is not written.
    """
    if values not in ("reward", "cost"):
        raise ValueError(f"values must be 'reward' or 'cost', got {values!r}")
    T, E, R, b0 = (np.asarray(getattr(pomdp, f), dtype=float) for f in ("T", "E", "R", "b0"))
    A, S, O = pomdp.num_actions, pomdp.num_states, pomdp.num_obs
    lines = [
        "# written by models.pomdp.to_cassandra",
        f"discount: {_fmt(discount)}",
        f"values: {values}",
        _names_line("states", pomdp.state_names, S),
        _names_line("actions", pomdp.action_names, A),
        _names_line("observations", pomdp.obs_names, O),
        "start: " + " ".join(_fmt(p) for p in b0),
        "",
    ]
    for a in range(A):
        lines.append(f"T: {a}")
        lines += [" ".join(_fmt(p) for p in row) for row in T[a]]
        lines.append("")
    if E.ndim == 2:
        lines.append("O: *")
        lines += [" ".join(_fmt(p) for p in row) for row in E]
        lines.append("")
    else:
        for a in range(A):
            lines.append(f"O: {a}")
            lines += [" ".join(_fmt(p) for p in row) for row in E[a]]
            lines.append("")
    sign = 1.0 if values == "reward" else -1.0
    for a in range(A):
        for s in range(S):
            lines.append(f"R: {a} : {s} : * : * {_fmt(sign * R[s, a])}")
    return "\n".join(lines) + "\n"


def _tokenize(text: str) -> list[str]:
    body = "\n".join(line.split("#", 1)[0] for line in text.splitlines())
    return body.replace(":", " : ").split()


class _Parser:
    def __init__(self, text: str):
        self.tokens = _tokenize(text)
        self.pos = 0

    def at_section(self, j: int) -> bool:
        tok = self.tokens
        if j >= len(tok) or tok[j] not in _KEYWORDS:
            return False
        nxt = tok[j + 1] if j + 1 < len(tok) else None
        return nxt == ":" or (tok[j] == "start" and nxt in ("include", "exclude"))

    def sections(self):
        """Yield `(keyword, body_tokens)`; the body runs to the next section keyword."""
        tok = self.tokens
        while self.pos < len(tok):
            if not self.at_section(self.pos):
                raise ValueError(f"Cassandra parse error: unexpected token {tok[self.pos]!r}")
            key = tok[self.pos]
            self.pos += 1
            if key == "start" and tok[self.pos] in ("include", "exclude"):
                key = f"start {tok[self.pos]}"
                self.pos += 1
            if tok[self.pos] != ":":
                raise ValueError(f"Cassandra parse error: expected ':' after {key!r}")
            self.pos += 1
            start = self.pos
            while self.pos < len(tok) and not self.at_section(self.pos):
                self.pos += 1
            yield key, tok[start : self.pos]


def _split_colons(body: list[str]) -> list[list[str]]:
    parts, cur = [], []
    for t in body:
        if t == ":":
            parts.append(cur)
            cur = []
        else:
            cur.append(t)
    parts.append(cur)
    return parts


def _numbers(tokens: list[str], n: int, what: str) -> np.ndarray:
    if len(tokens) != n:
        raise ValueError(f"Cassandra: {what} needs {n} numbers, got {len(tokens)}: {tokens[:8]}")
    try:
        return np.array([float(t) for t in tokens])
    except ValueError as err:
        raise ValueError(f"Cassandra: {what}: {err}") from None


def from_cassandra(text: str) -> tuple[POMDP, float]:
    """Parse a `.pomdp` file (pomdp-solve's grammar); return `(POMDP, discount)`.

    Supported: the header (`discount`, `values: reward|cost`, `states/actions/observations` as
    counts or name lists, `start:` as a distribution, `uniform`, a state, `start include:` /
    `start exclude:`), `T:` and `O:` entries, rows (also `uniform`, `T`'s `reset`) and matrices
    (also `uniform`, `T`'s `identity`), `*` wildcards everywhere, `R: a : s : s' : o r` with
    rows and matrices, later lines overriding earlier ones, `#` comments.

    Rewards `r(a, s, s', o)` are reduced to `R[s, a] = sum_{s', o} T(s'|s,a) E(o|s',a)
    r(a, s, s', o)`: the expected immediate reward, which leaves the expected return of every
    policy unchanged (the reward is earned before the agent sees `o`). `E` comes back 2-D when
    all actions share the same observation matrix, 3-D otherwise. Unspecified entries are 0
    (pomdp-solve's default), so rows must end up stochastic or construction fails.
    """
    parser = _Parser(text)
    header: dict = {}
    specs: list[tuple[str, list[str]]] = []
    for key, body in parser.sections():
        if key in ("T", "O", "R"):
            specs.append((key, body))
        else:
            if specs:
                raise ValueError(f"Cassandra: header entry {key!r} after the first T/O/R entry")
            header[key] = body

    def names_of(key):
        if key not in header or not header[key]:
            raise ValueError(f"Cassandra: missing '{key}:' in the header")
        body = header[key]
        if len(body) == 1 and body[0].isdigit():
            return int(body[0]), None
        return len(body), tuple(body)

    S, state_names = names_of("states")
    A, action_names = names_of("actions")
    O, obs_names = names_of("observations")

    def resolver(n, names, what):
        def index(tok):
            if tok == "*":
                return list(range(n))
            if names is not None and tok in names:
                return [names.index(tok)]
            if tok.isdigit() and int(tok) < n:
                return [int(tok)]
            raise ValueError(f"Cassandra: unknown {what} {tok!r}")

        return index

    s_idx = resolver(S, state_names, "state")
    a_idx = resolver(A, action_names, "action")
    o_idx = resolver(O, obs_names, "observation")

    discount = float(header.get("discount", ["1.0"])[0])
    values = header.get("values", ["reward"])[0]
    if values not in ("reward", "cost"):
        raise ValueError(f"Cassandra: values must be reward or cost, got {values!r}")

    if "start" in header:
        body = header["start"]
        if body == ["uniform"]:
            b0 = np.full(S, 1.0 / S)
        elif len(body) == 1 and S > 1:
            b0 = np.zeros(S)
            b0[s_idx(body[0])] = 1.0
        else:
            b0 = _numbers(body, S, "start")
    elif "start include" in header or "start exclude" in header:
        inc = "start include" in header
        listed = sorted({i for t in header["start include" if inc else "start exclude"]
                         for i in s_idx(t)})
        support = listed if inc else [s for s in range(S) if s not in listed]
        b0 = np.zeros(S)
        b0[support] = 1.0 / len(support)
    else:
        b0 = np.full(S, 1.0 / S)  # pomdp-solve's default start is uniform

    T = np.zeros((A, S, S))
    E = np.zeros((A, S, O))
    r4 = np.zeros((A, S, S, O))
    for key, body in specs:
        parts = _split_colons(body)
        if not parts[0]:
            raise ValueError(f"Cassandra: {key}: missing action")
        acts = a_idx(parts[0][0])
        where = f"{key}: " + " ".join(body[:9])
        if key == "T":
            if len(parts) == 3:
                (s,), (s2, p) = parts[1], parts[2]
                T[np.ix_(acts, s_idx(s), s_idx(s2))] = float(p)
            elif len(parts) == 2:
                s, rest = parts[1][0], parts[1][1:]
                if rest == ["uniform"]:
                    row = np.full(S, 1.0 / S)
                elif rest == ["reset"]:
                    row = b0
                else:
                    row = _numbers(rest, S, where)
                T[np.ix_(acts, s_idx(s))] = row
            elif len(parts) == 1:
                rest = parts[0][1:]
                if rest == ["uniform"]:
                    mat = np.full((S, S), 1.0 / S)
                elif rest == ["identity"]:
                    mat = np.eye(S)
                else:
                    mat = _numbers(rest, S * S, where).reshape(S, S)
                T[acts] = mat
            else:
                raise ValueError(f"Cassandra: cannot parse {where}")
        elif key == "O":
            if len(parts) == 3:
                (s,), (o, p) = parts[1], parts[2]
                E[np.ix_(acts, s_idx(s), o_idx(o))] = float(p)
            elif len(parts) == 2:
                s, rest = parts[1][0], parts[1][1:]
                row = np.full(O, 1.0 / O) if rest == ["uniform"] else _numbers(rest, O, where)
                E[np.ix_(acts, s_idx(s))] = row
            elif len(parts) == 1:
                rest = parts[0][1:]
                if rest == ["uniform"]:
                    mat = np.full((S, O), 1.0 / O)
                else:
                    mat = _numbers(rest, S * O, where).reshape(S, O)
                E[acts] = mat
            else:
                raise ValueError(f"Cassandra: cannot parse {where}")
        else:  # R
            if len(parts) == 4:
                (s,), (s2,), (o, r) = parts[1], parts[2], parts[3]
                r4[np.ix_(acts, s_idx(s), s_idx(s2), o_idx(o))] = float(r)
            elif len(parts) == 3:
                (s,), (s2, *rest) = parts[1], parts[2]
                r4[np.ix_(acts, s_idx(s), s_idx(s2))] = _numbers(rest, O, where)
            elif len(parts) == 2:
                s, rest = parts[1][0], parts[1][1:]
                r4[np.ix_(acts, s_idx(s))] = _numbers(rest, S * O, where).reshape(S, O)
            else:
                raise ValueError(f"Cassandra: cannot parse {where}")
    if values == "cost":
        r4 = -r4
    # Expected immediate reward: sum over s', o of T(s'|s,a) E(o|s',a) r(a,s,s',o).
    R = np.einsum("ast,ato,asto->sa", T, E, r4)
    E_out = E[0] if all(np.array_equal(E[0], E[a]) for a in range(A)) else E
    pomdp = POMDP(T=T, E=E_out, R=R, b0=b0, state_names=state_names,
                  action_names=action_names, obs_names=obs_names)
    return pomdp, discount


def tiger() -> POMDP:
    """The tiger problem (Kaelbling, Littman and Cassandra 1998), observe-first or act-first.

    Listening costs 1 and hears the tiger's side with probability 0.85; the wrong door costs
    100, the right one earns 10, and opening a door resets the tiger uniformly.
    """
    T = np.stack([np.eye(2), np.full((2, 2), 0.5), np.full((2, 2), 0.5)])
    E = np.stack([[[0.85, 0.15], [0.15, 0.85]], np.full((2, 2), 0.5), np.full((2, 2), 0.5)])
    R = np.array([[-1.0, -100.0, 10.0], [-1.0, 10.0, -100.0]])
    return POMDP(T=T, E=E, R=R, b0=[0.5, 0.5], state_names=("tiger-left", "tiger-right"),
                 action_names=("listen", "open-left", "open-right"),
                 obs_names=("hear-left", "hear-right"), first_obs_action=0)
