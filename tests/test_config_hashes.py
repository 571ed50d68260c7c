"""The config hash of every shipped config is pinned: ``sdre regress`` and every stored study
compare it, so a refactor of the config code (or a comment added to a file) must not move it.

The hash is of the normalized, parsed content (:attr:`StudyConfig.config_hash`), never of the
file's text: comment lines, such as the editors' schema modeline, do not enter it.
"""

from pathlib import Path

import pytest

from sdre_cli.study.config import load_config, parse_config
from sdre_cli.study.yaml_reader import parse_yaml

CONFIGS = Path(__file__).resolve().parents[1] / "configs"

# Computed before the config code was split by concern (commit 056a235): config hash, and the
# table keys of the study's gain tables.
PAPER_TABLES = ["1e9233b3b5735c14", "2ac9e56c772b2ccb", "3f534c96c55165ff", "56d5bd39678868b0"]
PINNED = {
    "controllers.yaml": ("3ee2c926c51a213c", PAPER_TABLES),
    "paper.yaml": ("00e6aeb4fdd8f3e4", PAPER_TABLES),
    "refinement.yaml": ("cdaada502e6fae3c", ["56d5bd39678868b0", "9ec96108235c847d", "f2584fa8a8303312"]),
    # Moved deliberately when the golden study began to ask for analysis.poles: all (schema 6).
    "regression.yaml": ("a6af5754a1fd638d", PAPER_TABLES),
    "saturation.yaml": ("05149c5eef5b3b68", PAPER_TABLES),
    "sweep.yaml": ("4f72d1d5228b6fbe", PAPER_TABLES),
}


def test_every_shipped_config_is_pinned():
    assert sorted(p.name for p in CONFIGS.glob("*.yaml")) == sorted(PINNED)


@pytest.mark.parametrize("name", sorted(PINNED))
def test_config_hash_is_pinned(name):
    cfg = load_config(CONFIGS / name)
    config_hash, tables = PINNED[name]
    assert cfg.config_hash == config_hash
    assert sorted({cfg.table_key(c, s) for c, s in cfg.scenario_pairs() if s.uses_table}) == tables


@pytest.mark.parametrize("name", sorted(PINNED))
def test_comments_do_not_enter_the_hash(name):
    text = (CONFIGS / name).read_text()
    bare = "\n".join(line for line in text.splitlines() if not line.lstrip().startswith("#"))
    other = "# yaml-language-server: $schema=elsewhere.json\n# another comment\n" + bare
    hashes = {parse_config(parse_yaml(t, name), name).config_hash for t in (text, bare, other)}
    assert hashes == {PINNED[name][0]}


def test_a_config_loads_in_under_50_ms_once_imported():
    # The modules a load needs are imported (the core's inertia and grid axes too); each shipped
    # config is then loaded for the first time. The median is judged, so one scheduling hiccup
    # of a shared machine does not decide. Measured: about 3 ms each on a busy 2-core machine.
    import time

    import sdre_cli.core.gain_table
    import sdre_cli.core.inertia  # noqa: F401

    times = []
    for path in sorted(CONFIGS.glob("*.yaml")):
        t0 = time.perf_counter()
        load_config(path)
        times.append(time.perf_counter() - t0)
    assert sorted(times)[len(times) // 2] < 0.050, times
