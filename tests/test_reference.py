"""docs/experiments.md's tables and docs/metrics.md are what the code's tables generate, and the
tables cover what the code has."""

import tomllib
from pathlib import Path

import pytest

from vbmsweep.engine.metrics import METRIC_DOCS, METRIC_NAMES
from vbmsweep.engine.params import PARAMETERS
from vbmsweep.sweep import config
from vbmsweep.sweep.reference import ROW_COLUMNS, input_columns, metrics_reference, with_experiments_reference

DOCS = Path(__file__).resolve().parents[1] / "docs"


def test_the_references_are_the_generated_ones():
    hint = "regenerate them: python -m vbmsweep.sweep.reference"
    text = (DOCS / "experiments.md").read_text()
    assert with_experiments_reference(text) == text, hint
    assert (DOCS / "metrics.md").read_text() == metrics_reference(), hint
    for name, spec in PARAMETERS.items():  # each parameter's row, with its default and range
        assert f"| `{name}` | {spec.default:g} | {spec.range_text().replace('|', chr(92) + '|')} |" in text, name


def test_every_top_level_key_is_documented_with_the_default_the_parser_uses():
    keys = {k: d for k, _, d, _, _ in config.EXPERIMENT_KEYS}
    assert set(keys) == config.TOP_KEYS
    exp = config.parse('name = "x"\n')
    parsed = {"seed": exp.seed, "method": exp.method, "dtype": exp.dtype, "substeps": exp.substeps,
              "use_observer": exp.use_observer, "leap": exp.leap, "chunk_size": exp.chunk_size,
              "controller": exp.controller, "description": exp.description,
              "horizon_s": exp.design.base["horizon_s"], "ts_s": exp.design.base["ts_s"]}
    for k, v in parsed.items():
        assert tomllib.loads(f"v = {keys[k]}")["v"] == v, k  # the documented default, read as TOML
    assert str(exp.output) == str(Path("results") / "x") and keys["output"] == '"results/<name>"'


@pytest.mark.slow
def test_every_column_of_a_dataset_is_documented(tmp_path):
    from vbmsweep.sweep.runner import run_experiment
    from vbmsweep.sweep.store import column_names

    text = 'name = "cols"\nhorizon_s = 60.0\n[design.axes]\nu_switch_v = [10.0, 12.0]\n'
    out = run_experiment(config.parse(text, output=tmp_path / "d"), progress=False)
    documented = {k for k, _, _ in ROW_COLUMNS} | set(input_columns()) | set(METRIC_DOCS)
    assert set(input_columns()) <= set(PARAMETERS)
    assert set(column_names(out)) == documented - {"start"}  # a trimmed start writes no start column
    neutral = run_experiment(config.parse('start = "neutral"\n' + text, output=tmp_path / "n"), progress=False)
    assert set(column_names(neutral)) == documented
    assert list(METRIC_DOCS) == list(METRIC_NAMES)
