"""The report as a reader sees it: the verdict first, against a recomputation from runs.parquet;
index.html parsed (anchors, images, table widths, every requirement); --fail-on-verdict's exit status;
the console's verdict; numbers without float noise."""

import math
from html.parser import HTMLParser

import pandas as pd
import pytest
from test_montecarlo import small_config
from typer.testing import CliRunner

from sdre_cli.cli import app
from sdre_cli.console import summary_text
from sdre_cli.pipeline import run_study
from sdre_cli.report import verdict as V
from sdre_cli.report.build import build_report
from sdre_cli.report.compare import fmt_pair, fmt_pct
from sdre_cli.report.page import MAX_COLUMNS, cell, split_columns
from sdre_cli.storage.results import read_runs
from sdre_cli.study.config import Requirements, parse_config
from sdre_cli.study.summary import scenario_summary
from sdre_cli.study.verdict import verdict_table

RUNS = 80  # the fewest with which a scenario can pass is 73 (Wilson lower bound of 73/73 >= 0.95)
FINAL_DEG = 1.0


def _study(path, cases, levels, trajectories, torque_limit=0.02):
    d = small_config(runs=RUNS, step=10.0, horizon=1500.0)
    d["cases"] = [c for c in d["cases"] if c["name"] in cases]
    d["montecarlo"]["levels"] = d["montecarlo"]["levels"][:levels]
    d["montecarlo"].update(trajectories=trajectories, batch_size=100)
    d["requirements"].update(torque_limit_Nm=torque_limit, final_angle_max_deg=FINAL_DEG)
    run_study(parse_config(d, "v.yaml"), path, jobs=1)
    return path


@pytest.fixture(scope="module")
def failing(tmp_path_factory):
    """case1 exceeds the torque limit in every run (it fails); case2 meets everything; two levels."""
    study = _study(tmp_path_factory.mktemp("v") / "failing", ["case1", "case2"], 2, 2)
    return study, build_report(study, say=lambda m: None)


def _wilson(k, n, z=1.96):
    p = k / n
    centre, half = p + z * z / (2 * n), z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return (centre - half) / (1 + z * z / n), (centre + half) / (1 + z * z / n)


def test_verdict_matches_a_recomputation_from_runs(failing):
    study, rep = failing
    runs, meta = read_runs(study)
    table, prov = V.read_csv(rep / V.FILE)
    assert prov["kind"] == "verdict" and prov["config_hash"] == meta["config_hash"] and prov["study"] == "small"
    limits = {"peak torque": ("max_torque_Nm", 0.02), "settling": ("settling_time_s", 1000.0)}
    limits["final pointing"] = ("final_angle_deg", FINAL_DEG)
    assert len(table) == 2 * 2 * (len(limits) + 1)
    for r in table.itertuples():
        g = runs[(runs["case"] == r.case) & (runs["level"] == r.level) & (runs["run"] >= 1)]
        ok = g["status"] == "ok"
        if r.requirement == "all requirements":
            passing = ok.copy()
            for col, lim in limits.values():
                passing &= g[col] <= lim
        else:
            col, lim = limits[r.requirement]
            passing = ok & (g[col] <= lim)
            assert r.limit == lim
        k, n = int(passing.sum()), len(g)
        lo, hi = _wilson(k, n)
        assert (r.runs, r.passing) == (n, k) == (RUNS, r.passing)
        assert r.wilson_low == pytest.approx(max(lo, 0.0), abs=1e-12)
        assert r.wilson_high == pytest.approx(min(hi, 1.0), abs=1e-12)
        assert r.verdict == ("PASS" if lo >= 0.95 else "FAIL")
    one = table.set_index(["case", "level", "requirement"])
    for lv in ("10pct", "20pct"):
        # case1's peak torque (0.064 N m at t = 0, which the inertia does not change) fails in every run.
        assert one.loc[("case1", lv, "peak torque"), "passing"] == 0
        assert one.loc[("case1", lv, "peak torque"), "deciding"]
        assert one.loc[("case2", lv, "all requirements"), "verdict"] == "PASS"
        assert one.loc[("case2", lv, "all requirements"), "passing"] == RUNS


class _Page(HTMLParser):
    def __init__(self):
        super().__init__()
        self.ids, self.links, self.imgs, self.rows, self.text = set(), [], [], [], []
        self._row = None
        self._stack = []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if "id" in a:
            self.ids.add(a["id"])
        if tag == "a" and a.get("href", "").startswith("#"):
            self.links.append(a["href"][1:])
        if tag == "img":
            self.imgs.append(a)
        if tag == "tr":
            self._row = 0
        if tag in ("td", "th") and self._row is not None:
            self._row += 1
        if tag == "section":
            self._stack.append(a.get("id"))

    def handle_endtag(self, tag):
        if tag == "tr":
            self.rows.append(self._row)
            self._row = None
        if tag == "section":
            self._stack.pop()

    def handle_data(self, data):
        self.text.append((tuple(self._stack), data))


def test_index_html_as_a_reader_sees_it(failing):
    _, rep = failing
    page = _Page()
    page.feed((rep / "index.html").read_text())
    assert page.links and set(page.links) <= page.ids  # every entry of the contents resolves
    assert {"verdict", "verdict-case1", "verdict-case2", "table1", "nominal", "montecarlo"} <= set(page.links)
    assert page.imgs
    for img in page.imgs:
        assert (rep / img["src"]).is_file() and img.get("alt", "").strip(), img
    assert max(page.rows) <= MAX_COLUMNS  # Table 1 of two levels had 17 columns before it was split
    verdict_text = " ".join(d for where, d in page.text if where and where[0] == "verdict")
    for header in ("peak torque <= 0.02 N m", "settling <= 1000 s", f"final pointing <= {FINAL_DEG:g} deg"):
        assert header in verdict_text, header
    # The page opens with the verdict, before the provenance.
    html = (rep / "index.html").read_text()
    assert html.index('<section id="verdict">') < html.index('<section id="provenance">')


def test_fail_on_verdict_exit_status(failing, tmp_path):
    study, _ = failing
    r = CliRunner().invoke(app, ["report", str(study), "--out", str(tmp_path / "r1"), "--fail-on-verdict"])
    assert r.exit_code == 1
    lines = [x for x in r.output.splitlines() if x.startswith("verdict:")]
    assert len(lines) == 1 and "FAIL in 2 of 4 scenario(s)" in lines[0]
    assert "case1/10pct (peak torque 0/80)" in lines[0] and "case2" not in lines[0]
    passing = _study(tmp_path / "passing", ["case2"], 1, 0)
    r = CliRunner().invoke(app, ["report", str(passing), "--fail-on-verdict"])
    assert r.exit_code == 0 and "verdict:" not in r.output, r.output
    table, _ = V.read_csv(passing / "report" / V.FILE)
    assert set(table["verdict"]) == {"PASS"}


def _runs(n_slow):
    """One scenario of 100 perturbed runs within the torque limit, ``n_slow`` of them settling too late."""
    rows = [dict(case="c", controller="k", level="x", run=0, status="ok", max_torque_Nm=0.01, settling_time_s=1.0)]
    for r in range(1, 101):
        slow = 2000.0 if r <= n_slow else 100.0
        rows.append(
            dict(case="c", controller="k", level="x", run=r, status="ok", max_torque_Nm=0.01, settling_time_s=slow)
        )
    return pd.DataFrame(rows).assign(effort_Nms=1.0, reason=None)


def test_console_summary_prints_the_verdict_of_every_requirement():
    req = Requirements()
    text = summary_text(scenario_summary(_runs(3), req), verdict_table(_runs(3), req))
    header, _, row = text.splitlines()
    assert "peak torque <= 0.02 N m" in header and "settling <= 1000 s" in header and "verdict" in header
    # 97 of 100 settle: the torque column alone read 100 % before (issue 21, item 11).
    assert "  100 %  " in row and "  97 % FAIL  " in row and row.rstrip().endswith("FAIL (settling)")
    ok = summary_text(scenario_summary(_runs(0), req), verdict_table(_runs(0), req))
    assert ok.splitlines()[2].rstrip().endswith("PASS")


def test_numbers_read_without_float_noise():
    assert cell(1e-6) == "10⁻⁶" and cell(1.5e-6) == "1.5×10⁻⁶" and cell(2.5e7) == "2.5×10⁷"
    assert cell(0.06376) == "0.06376" and cell(1584.0) == "1584" and cell(0.1 + 0.2) == "0.3"
    assert fmt_pct(-1.32e-14) == "0 %" and fmt_pct(0.0106) == "+0.0106 %" and fmt_pct(-2.5) == "-2.5 %"
    # "J = 2.7 against 2.7" (issue 21, item 10): as many digits as tell the two apart.
    assert fmt_pair(2.70003, 2.69974, 4) == ("2.7000", "2.6997")
    # ... but a difference the paragraph calls "the same" (round-off) is not spelled out to 12 digits.
    assert fmt_pair(0.105399041533, 0.1053990415331, 3) == ("0.105", "0.105")
    assert fmt_pair(0.5, 0.5, 4) == ("0.5", "0.5")


def test_wide_tables_are_split_with_their_keys():
    wide = pd.DataFrame([list(range(60))], columns=[f"c{i}" for i in range(60)])
    parts = split_columns(wide, keys=2)
    assert all(len(p.columns) <= MAX_COLUMNS and list(p.columns[:2]) == ["c0", "c1"] for p in parts)
    assert sorted({c for p in parts for c in p.columns}) == sorted(wide.columns)
