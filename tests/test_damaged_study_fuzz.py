"""A damaged-study fuzz (issue 19): Hypothesis damages a copy of a real small study (columns dropped
or retyped, nulls, duplicated or deleted rows, garbled provenance, stray files at other depths) and
every reader must either read it or refuse it with one line, writing nothing.

The readers are :func:`~sdre_cli.pipeline.open_study` (its runs, trajectories and dataset) and the
report's checks before it writes (:func:`~sdre_cli.report.build.check_study`); a handful of damages
also render the whole report.
"""

import json
import shutil
import tempfile
import time
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
from damaged_study import CASE, LEVEL, PART, TABLE, copy_study, edit_runs, read_with_meta, set_field, template, tree
from damaged_study import write_with_meta as write
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sdre_cli.errors import SdreError
from sdre_cli.pipeline import open_study
from sdre_cli.report.build import build_report, check_study
from sdre_cli.storage.schema import RUN_COLUMNS

EXAMPLES = 300


@pytest.fixture(scope="module")
def S(tmp_path_factory):
    return template(tmp_path_factory)


# ---------------------------------------------------------------- damages

junk = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**70), 2**70)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=12),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=8), inner, max_size=3),
    max_leaves=6,
)
"""Any JSON value (NaN and infinities too, as Python's json writes them)."""

FIELDS = [
    "kind",
    "schema_version",
    "study",
    "package_version",
    "config_hash",
    "table_hashes",
    f"table_hashes.{CASE}--sdre-table",
    "seed",
    "trajectories",
    "trajectories.runs",
    "trajectories.step_s",
    "document",
    "overrides",
    "overrides.runs",
    "overrides.trajectories",
    "config",
    "config.name",
    "config.cases",
    "config.cases.0",
    "config.cases.0.name",
    "config.cases.0.q1",
    "config.cases.0.controller",
    "config.controllers",
    "config.requirements",
    "config.requirements.torque_limit_Nm",
    "config.requirements.final_angle_max_deg",
    "config.requirements.unknown",
    "config.simulation",
    "config.simulation.horizon_s",
    "config.simulation.output_step_s",
    "config.montecarlo",
    "config.montecarlo.runs",
    "config.montecarlo.seed",
    "config.montecarlo.levels",
    "config.montecarlo.levels.0",
    "config.montecarlo.levels.0.name",
    "config.montecarlo.levels.0.percent",
    "config.montecarlo.sweep",
    "config.montecarlo.trajectories",
    "config.breakpoints",
    "config.breakpoints.sigma_1",
    "config.actuator",
    "config.actuator.torque_limit_Nm",
    "config.environment",
    "config.environment.gravity_gradient",
    "config.inertia_kg_m2",
]

COLUMNS = sorted(RUN_COLUMNS)
TYPES = [pa.string(), pa.int64(), pa.int8(), pa.uint64(), pa.float64(), pa.float32(), pa.bool_(), pa.null()]


def _cast(col: pa.ChunkedArray, typ: pa.DataType) -> pa.ChunkedArray:
    if pa.types.is_null(typ):
        return pa.chunked_array([pa.nulls(len(col))])
    try:
        return pc.cast(col, typ, safe=False)
    except (pa.ArrowException, ValueError):
        return pa.chunked_array([pa.nulls(len(col), typ)])


@st.composite
def runs_damage(draw):
    """A function that damages the runs table and its provenance."""
    kind = draw(st.sampled_from(["drop", "retype", "nulls", "dup", "delete", "shuffle", "field", "delete_field"]))
    col = draw(st.sampled_from(COLUMNS))
    typ = draw(st.sampled_from(TYPES))
    row = draw(st.integers(0, 5))
    field = draw(st.sampled_from(FIELDS))
    value = draw(junk)

    def damage(t: pa.Table, m: dict) -> tuple[pa.Table, dict]:
        i = row % t.num_rows if t.num_rows else 0
        if kind in ("drop", "retype", "nulls") and col not in t.column_names:
            return t, m  # dropped by an earlier damage
        if kind == "drop":
            return t.drop_columns([col]), m
        if kind == "retype":
            return t.set_column(t.column_names.index(col), col, _cast(t[col], typ)), m
        if kind == "nulls":
            mask = pa.array([k == i for k in range(t.num_rows)])
            nulls = pc.if_else(mask, pa.scalar(None, t[col].type), t[col])
            return t.set_column(t.column_names.index(col), col, nulls), m
        if kind == "dup":
            return pa.concat_tables([t, t.slice(i, 1)]), m
        if kind == "delete":
            return t.filter(pa.array([k != i for k in range(t.num_rows)])), m
        if kind == "shuffle":
            return t.take(list(reversed(range(t.num_rows)))), m
        if kind == "field":
            return t, set_field(m, field, value)
        return t, set_field(m, field, ...)

    damage.label = f"runs {kind} {col} {typ} {row} {field} {value!r}"
    return damage


GARBLE = [b"", b"{", b"null", b"[]", b'"x"', b"\xff\xfe", b'{"kind": "runs"}', b"NaN", b"[" * 10**5 + b"]" * 10**5]


@st.composite
def file_damage(draw):
    """A function that damages the files of a study directory other than the runs table's columns."""
    kind = draw(
        st.sampled_from(["garble_meta", "stray_parquet", "stray_text", "junk_parquet", "part_meta", "table_meta", "rm"])
    )
    where = draw(
        st.sampled_from(
            [
                "trajectories/x.parquet",
                f"trajectories/case={CASE}/x.parquet",
                f"trajectories/case={CASE}/level={LEVEL}/part-00000.parquet",
                f"trajectories/backup/case={CASE}/level={LEVEL}/part-00000.parquet",
                f"trajectories/case={CASE}/controller=sdre-table/level={LEVEL}/sub/part-00001.parquet",
                f"trajectories/case={CASE}/controller=sdre-table/level={LEVEL}/copy.parquet",
                f"trajectories/case={CASE}/controller=lqr/level={LEVEL}/part-00000.parquet",
                f"trajectories/case=/controller=sdre-table/level={LEVEL}/part-00000.parquet",
                f"trajectories/case={CASE}/controller=sdre-table/level={LEVEL}/part-00001.parquet",
            ]
        )
    )
    garble = draw(st.sampled_from(GARBLE))
    field = draw(
        st.sampled_from(
            ["config_hash", "table_hashes", f"table_hashes.{CASE}--sdre-table", "kind", "content_hash"]
            + ["breakpoints", "breakpoints.sigma_1", "breakpoints.omega_3", "schema_version"]
        )
    )
    value = draw(junk)
    gone = draw(st.sampled_from([str(PART), str(TABLE), "tables", "trajectories", "runs.parquet"]))

    def damage(study: Path) -> None:
        if kind == "garble_meta":
            if (study / "runs.parquet").is_file():
                write(study / "runs.parquet", pq.read_table(study / "runs.parquet"), garble)
        elif kind in ("stray_parquet", "stray_text", "junk_parquet"):
            dst = study / where
            dst.parent.mkdir(parents=True, exist_ok=True)
            if kind == "stray_parquet":
                if (study / PART).is_file():  # else removed by an earlier damage
                    shutil.copyfile(study / PART, dst)
            elif kind == "stray_text":
                dst.with_name("README.user").write_text("a user's notes")
            else:
                dst.write_bytes(garble + b"PAR1")
        elif kind in ("part_meta", "table_meta"):
            path = study / (PART if kind == "part_meta" else TABLE)
            if path.is_file():
                table, meta = read_with_meta(path)
                write(path, table, set_field(meta, field, value))
        else:
            path = study / gone
            if path.is_dir():
                shutil.rmtree(path)
            elif path.is_file():
                path.unlink()

    damage.label = f"files {kind} {where} {garble!r} {field} {value!r} {gone}"
    return damage


damages = st.lists(st.one_of(runs_damage(), file_damage()), min_size=1, max_size=3)


def _apply(study: Path, ds: list) -> None:
    for d in ds:
        if d.label.startswith("runs"):
            path = study / "runs.parquet"
            if not path.is_file():
                continue
            try:
                table, meta = read_with_meta(path)
            except (KeyError, json.JSONDecodeError, UnicodeDecodeError, RecursionError, pa.ArrowException):
                continue  # garbled by an earlier damage (a nesting too deep for json is one)
            if not isinstance(meta, dict):
                continue
            table, meta = d(table, meta)
            write(path, table, meta)
        else:
            d(study)


def _open_and_read(study: Path) -> None:
    """What a user of :func:`~sdre_cli.pipeline.open_study` reads."""
    s = open_study(study)
    s.trajectories(CASE, LEVEL, runs=[0])
    s.dataset.to_table()


READERS = (check_study, _open_and_read)
"""The report's checks before it writes anything, and the Python API."""


def _reads_or_one_line(study: Path, read) -> str:
    before = tree(study)
    try:
        read(study)
        outcome = "read"
    except SdreError as exc:
        msg = str(exc)
        assert msg and "\n" not in msg and "\r" not in msg, repr(msg)
        assert len(msg) < 1000, msg
        outcome = "refused"
    assert tree(study) == before, "a reader wrote into the study"
    return outcome


OUTCOMES: dict[str, int] = {}


def test_damaged_studies_read_or_refuse_in_one_line(S):
    started = time.monotonic()

    @settings(
        max_examples=EXAMPLES,
        deadline=None,
        derandomize=True,
        database=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    )
    @given(damages)
    def check(ds):
        with tempfile.TemporaryDirectory() as tmp:
            study = copy_study(S, Path(tmp) / "S")
            _apply(study, ds)
            for read in READERS:
                outcome = _reads_or_one_line(study, read)
                OUTCOMES[outcome] = OUTCOMES.get(outcome, 0) + 1
            OUTCOMES["examples"] = OUTCOMES.get("examples", 0) + 1

    check()
    elapsed = time.monotonic() - started
    assert OUTCOMES["examples"] >= EXAMPLES, OUTCOMES
    # Both outcomes occur: the fuzz is neither all refusals nor all harmless.
    assert OUTCOMES.get("read", 0) > 10 and OUTCOMES.get("refused", 0) > EXAMPLES / 2, OUTCOMES
    # Speed is measured, not asserted (a loaded machine is no failure): the figure is in the log.
    print(f"damaged-study fuzz: {OUTCOMES['examples']} examples in {elapsed:.1f} s")


def _shuffled(t, m):
    return t.take(list(reversed(range(t.num_rows)))), m


def _narrowed(t, m):
    i = t.column_names.index("n_steps")
    return t.set_column(i, "n_steps", pc.cast(t["n_steps"], pa.int16())), m


def _garbled_seed(t, m):
    return t, set_field(m, "seed", "x")


def _readme(study: Path) -> None:
    (study / "trajectories" / "README.user").write_text("a user's notes")
    (study / PART).with_name("notes.txt").write_text("more notes")


RENDERED = [
    ("rows reversed", lambda s: edit_runs(s, _shuffled), "read"),
    ("n_steps as int16", lambda s: edit_runs(s, _narrowed), "read"),
    ("a user's notes in trajectories/", _readme, "read"),
    ("tables/ removed", lambda s: shutil.rmtree(s / "tables"), "refused"),
    ("seed a string", lambda s: edit_runs(s, _garbled_seed), "refused"),
]
"""A handful of damages rendered through the whole report, and what each must give."""


@pytest.mark.parametrize("what, damage, expected", RENDERED, ids=[r[0] for r in RENDERED])
def test_a_handful_of_damaged_studies_render_or_refuse_in_one_line(S, tmp_path, what, damage, expected):
    study = copy_study(S, tmp_path / "S")
    damage(study)
    out = tmp_path / "rep"
    assert _reads_or_one_line(study, lambda s: build_report(s, out, say=lambda m: None)) == expected
    assert (out / "index.html").is_file() == (expected == "read")
