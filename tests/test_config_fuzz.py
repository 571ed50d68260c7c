"""Fuzz the config loader: every mutation of the paper's config loads and passes the
resource check, or is refused with one short line; nothing else is raised, and
nothing is written.

Each example mutates ``configs/paper.yaml`` structurally (types; NaN, inf, huge,
tiny and negative numbers; empty, long and unicode strings; shared values, which
YAML writes as anchors and aliases; extra and missing keys), writes it as YAML,
then mutates the text (alias bombs, bad UTF-8 bytes, duplicate keys, deep
nesting, stray YAML syntax, truncation), and runs it in-process through
:func:`load_config` and :func:`check_resources`.
"""

import copy
import math
import tempfile
import warnings
from pathlib import Path

import yaml
from conftest import PAPER
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sdre_cli.errors import SdreError
from sdre_cli.study.config import load_config
from sdre_cli.study.resources import check_resources

BASE = yaml.safe_load(PAPER.read_text())


def _paths(obj, prefix=()):
    """Every path (tuple of keys and indices) into ``obj``, containers included."""
    out = [prefix]
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += _paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out += _paths(v, prefix + (i,))
    return out


def _at(data, path):
    for k in path:
        data = data[k]
    return data


PATHS = [p for p in _paths(BASE) if p]
LEAVES = [p for p in PATHS if not isinstance(_at(BASE, p), (dict, list)) or p[-1] in ("sigma", "omega_deg_s")]
MAPPINGS = [p for p in _paths(BASE) if isinstance(_at(BASE, p), dict)]

HOSTILE = [
    math.nan,
    math.inf,
    -math.inf,
    0,
    -0.0,
    -1,
    -1e300,
    1e308,
    5e-324,
    1e-300,
    10**400,
    -(10**400),
    2**31,
    2**63,
    2**64,
    2**128,
    10**9,
    1e-7,
    1e-5,
    1e12,
    True,
    False,
    None,
    "",
    " ",
    "x" * 20_000,
    "ñame",
    "名前",
    "..",
    ".",
    "a/b",
    "\x00",
    "1e-7",
    "1e300",
    [],
    {},
    [[]],
    [[1, 2], [3]],
    [1e300, -1e300, 0],
    [-1, 0, 1, 2],
    list(range(200)),
    [i / 15 - 1 for i in range(31)],
    [-5.0, -2.5, 0.0, 2.5, 5.0],
    {"a": 1},
]

scalars = st.one_of(
    st.sampled_from(HOSTILE),
    st.integers(),
    st.integers(min_value=-(10**60), max_value=10**60),
    st.floats(),
    st.floats(min_value=-10, max_value=10),
    st.text(max_size=30),
    st.booleans(),
    st.none(),
)
values = st.recursive(
    scalars,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=5), inner, max_size=3),
    max_leaves=8,
)
keys = st.one_of(st.text(max_size=20), st.integers(), st.none(), st.sampled_from(["name", "runs", "sigma", "x" * 2000]))

structural = st.one_of(
    st.tuples(st.just("set"), st.sampled_from(PATHS), values),
    st.tuples(st.just("delete"), st.sampled_from(PATHS)),
    st.tuples(st.just("add"), st.sampled_from(MAPPINGS), keys, values),
    st.tuples(st.just("share"), st.sampled_from(PATHS), st.sampled_from(PATHS)),
    st.tuples(st.just("recursive"), st.sampled_from(PATHS)),
)

SNIPPETS = [
    ": ",
    "- ",
    "[",
    "]",
    "{",
    "}",
    ",",
    "&a ",
    "*a",
    "*b",
    "!!binary ",
    "!!python/object/apply:os.system ['true'] ",
    "!!int ",
    "!!float ",
    "!!timestamp ",
    "2001-13-45",
    "!custom ",
    "<<: *a\n",
    "? ",
    "---\n",
    "...\n",
    "%YAML 1.1\n",
    "\t",
    "#",
    "'",
    '"',
    "|\n",
    ">\n",
    "\n  ",
    "\\",
    "\ufeff",
    "\x85",
    "\u2028",
    "1" * 2000,
    "0x" + "f" * 1500,
    ":".join(["1"] * 500),
]

textual = st.one_of(
    st.tuples(
        st.just("bomb"), st.sampled_from(["name", "horizon_s", "sigma", "runs", "cases", "q1"]), st.integers(2, 9)
    ),
    st.tuples(st.just("dup"), st.integers(0, 60)),
    st.tuples(st.just("bytes"), st.integers(0, 2000), st.binary(min_size=1, max_size=4)),
    st.tuples(st.just("insert"), st.integers(0, 2000), st.sampled_from(SNIPPETS)),
    st.tuples(st.just("truncate"), st.integers(0, 2000)),
    st.tuples(
        st.just("nest"),
        st.sampled_from(["name", "horizon_s", "sigma"]),
        st.integers(1, 3000),
        st.sampled_from(["[", "{a: ", "- "]),
    ),
    st.tuples(st.just("big"), st.integers(900_000, 1_100_000)),
)


def _parent(data, path):
    return _at(data, path[:-1])


def _apply(data, op):
    kind = op[0]
    try:
        if kind == "set":
            _parent(data, op[1])[op[1][-1]] = copy.deepcopy(op[2])
        elif kind == "delete":
            parent = _parent(data, op[1])
            del parent[op[1][-1]]
        elif kind == "add":
            node = _at(data, op[1])
            if isinstance(node, dict):
                node[op[2]] = copy.deepcopy(op[3])
        elif kind == "share":
            src = _parent(data, op[1])[op[1][-1]]
            _parent(data, op[2])[op[2][-1]] = src
        elif kind == "recursive":
            loop = [1]
            loop.append(loop)
            _parent(data, op[1])[op[1][-1]] = loop
    except (KeyError, IndexError, TypeError):
        pass  # an earlier mutation removed or replaced the path


def _mutate_text(text: str, op) -> bytes:
    kind = op[0]
    if kind == "bomb":
        lines = ['b0: &b0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
        for i in range(1, op[2]):
            lines.append(f"b{i}: &b{i} [" + ", ".join([f"*b{i - 1}"] * 9) + "]")
        head = "\n".join(lines) + "\n"
        text = head + "\n".join(
            (line.split(":")[0] + f": *b{op[2] - 1}") if line.strip().startswith(op[1] + ":") else line
            for line in text.splitlines()
        )
    elif kind == "dup":
        lines = text.splitlines()
        i = op[1] % max(len(lines), 1)
        text = "\n".join(lines[: i + 1] + lines[i : i + 1] + lines[i + 1 :])
    elif kind == "bytes":
        raw = text.encode("utf-8", "surrogateescape")
        i = op[1] % (len(raw) + 1)
        return raw[:i] + op[2] + raw[i:]
    elif kind == "insert":
        i = op[1] % (len(text) + 1)
        text = text[:i] + op[2] + text[i:]
    elif kind == "truncate":
        text = text[: op[1] % (len(text) + 1)]
    elif kind == "nest":
        text = "\n".join(
            (line.split(":")[0] + ": " + op[3] * op[2]) if line.strip().startswith(op[1] + ":") else line
            for line in text.splitlines()
        )
    elif kind == "big":
        text = text + "\n#" + "x" * (op[1] - len(text.encode("utf-8", "surrogateescape")))
    return text.encode("utf-8", "surrogateescape")


def _check(raw: bytes) -> None:
    """Load ``raw`` as a config file and check its resources: pass, or one short SdreError line."""
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        path = tmp / "c.yaml"
        path.write_bytes(raw)
        out = tmp / "out"
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # a RuntimeWarning is a failure, not noise before the error line
            try:
                cfg = load_config(path)
                check_resources(cfg, out_dir=out, jobs=1)
            except SdreError as exc:
                msg = str(exc)
                assert "\n" not in msg and "\r" not in msg, msg[:500]
                assert 0 < len(msg) < 300, (len(msg), msg[:500])
                assert msg.startswith(str(path)) or msg.startswith("--"), msg
        assert sorted(p.name for p in tmp.iterdir()) == ["c.yaml"]


@settings(
    max_examples=300,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
@given(
    st.lists(structural, max_size=4),
    st.lists(textual, max_size=2),
    st.booleans(),
)
def test_config_fuzz(structural_ops, text_ops, unicode_dump):
    """Structural mutations, then text mutations, of the paper's config."""
    data = copy.deepcopy(BASE)
    for op in structural_ops:
        _apply(data, op)
    raw = yaml.safe_dump(data, sort_keys=False, allow_unicode=unicode_dump, width=120).encode()
    for op in text_ops:
        raw = _mutate_text(raw.decode("utf-8", "surrogateescape"), op)
    _check(raw)


@settings(
    max_examples=300, deadline=None, derandomize=True, database=None, suppress_health_check=[HealthCheck.too_slow]
)
@given(st.lists(st.tuples(st.just("set"), st.sampled_from(LEAVES), scalars), min_size=1, max_size=3))
def test_config_fuzz_fields(ops):
    """One to three fields set to hostile values, the rest valid: reaches every field's checks
    and the resource estimate."""
    data = copy.deepcopy(BASE)
    for op in ops:
        _apply(data, op)
    _check(yaml.safe_dump(data, sort_keys=False, allow_unicode=True, width=120).encode())


ISSUE12_BASE = copy.deepcopy(BASE)
ISSUE12_BASE["actuator"] = {"torque_limit_Nm": 0.02}
ISSUE12_BASE["environment"] = {"gravity_gradient": True}
ISSUE12_BASE["simulation"]["control_period_s"] = 1.0
ISSUE12_BASE["requirements"]["final_angle_max_deg"] = 0.25
ISSUE12_BASE["montecarlo"]["levels"][0].update(initial_angle_deg=10, initial_rate_deg_s=0.01)
ISSUE12_SWEEP = copy.deepcopy(ISSUE12_BASE)
del ISSUE12_SWEEP["montecarlo"]["levels"]
ISSUE12_SWEEP["montecarlo"]["sweep"] = {
    "mode": "principal",
    "percent": [0, 5, 10],
    "axis_angle_deg_per_percent": 0.5,
    "initial_angle_deg": 5,
}
ISSUE12_LEAVES = [
    ("actuator", "torque_limit_Nm"),
    ("environment", "gravity_gradient"),
    ("simulation", "control_period_s"),
    ("requirements", "final_angle_max_deg"),
    ("montecarlo", "levels", 0, "initial_angle_deg"),
    ("montecarlo", "levels", 0, "initial_rate_deg_s"),
    ("montecarlo", "sweep"),
    ("montecarlo", "sweep", "percent"),
    ("montecarlo", "sweep", "percent", 1),
    ("montecarlo", "sweep", "mode"),
    ("montecarlo", "sweep", "axis_angle_deg_per_percent"),
    ("montecarlo", "sweep", "initial_angle_deg"),
]


@settings(
    max_examples=150, deadline=None, derandomize=True, database=None, suppress_health_check=[HealthCheck.too_slow]
)
@given(
    st.booleans(),
    st.lists(st.tuples(st.just("set"), st.sampled_from(ISSUE12_LEAVES), values), min_size=1, max_size=3),
)
def test_config_fuzz_issue12_fields(use_sweep, ops):
    """The actuator, environment, control-period, final-pointing, initial-dispersion and sweep keys
    set to hostile values (on a config that has them all, with levels or with a sweep)."""
    data = copy.deepcopy(ISSUE12_SWEEP if use_sweep else ISSUE12_BASE)
    for op in ops:
        _apply(data, op)
    _check(yaml.safe_dump(data, sort_keys=False, allow_unicode=True, width=120).encode())
