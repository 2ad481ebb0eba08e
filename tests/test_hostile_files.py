"""Every config, campaign spec and design file is hostile until checked: a bad one is one line and exit 2,
never a traceback, a hang or unbounded memory (bench/bench_fuzz_files.py runs 10,000 files a kind)."""

from __future__ import annotations

import dataclasses
import json
import os
import random
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from hostile_files import ROOT, load_one, mutants, shipped
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sr_mav.campaign.spec import MAX_CELLS, MAX_MISSIONS, CampaignSpec
from sr_mav.config import (
    MAX_MISSION_PLANT_STEPS,
    SRConfig,
    SRMavConfig,
    bounds_markdown,
    field_bounds,
    load_config,
)
from sr_mav.config.files import MAX_FILE_BYTES, MAX_NESTING
from sr_mav.control.design import build_design
from sr_mav.control.design_file import P_EIGENVALUE_RANGE, P_MAX_CONDITION, load_design
from sr_mav.errors import ConfigError, SRMavError
from sr_mav.rl.evaluate import MAX_SEEDS
from sr_mav.vehicle.airframe import BOUNDS as AIRFRAME_BOUNDS

EXAMPLES = ROOT / "docs" / "examples"
PX4_DESIGN = json.loads((EXAMPLES / "px4_sih_design.json").read_text())
AUTHORS = ROOT.parent / "shared" / "reference" / "authors-design.json"


def _write(tmp_path: Path, name: str, content: str | bytes) -> Path:
    path = tmp_path / name
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    return path


def _one_line(exc: pytest.ExceptionInfo) -> str:
    text = str(exc.value)
    assert "\n" not in text and len(text) < 400, text
    return text


# ---------------------------------------------------------------------------------------------- the bounds


def test_every_numeric_field_states_a_bound_that_holds_its_default():
    numeric = []

    def walk(obj, prefix=""):
        for f in dataclasses.fields(obj):
            value = getattr(obj, f.name)
            if dataclasses.is_dataclass(value):
                walk(value, f"{prefix}{f.name}.")
            elif isinstance(value, (float, tuple)) and not isinstance(value, bool):
                numeric.append(prefix + f.name)

    walk(SRMavConfig())
    rows = field_bounds()
    assert [name for name, _, _ in rows] == numeric
    for name, default, bound in rows:
        assert all(bound.holds(v) for v in (default if isinstance(default, tuple) else (default,))), name


def test_the_docs_tables_are_the_bounds():
    docs = (ROOT / "docs" / "config.md").read_text()
    assert bounds_markdown() in docs
    assert all(f"| `{name}` | {bound.text()} |" in docs for name, bound in AIRFRAME_BOUNDS.items())


@pytest.mark.parametrize(("text", "fragment"), [
    ("[mission]\nmax_time_s = 1e300\n", "config.mission.max_time_s must be in (0, 86400] s, got 1e+300"),
    ("[mission]\ngoal = [1e300, 0, 0]\n", "config.mission.goal must be in [-10000, 10000] m, got 1e+300"),
    ("[control]\ndt_plant_s = 1e-12\n", "config.control.dt_plant_s must be in [0.0001, 0.01] s, got 1e-12"),
    ("[sr]\nt_mc_s = 1e300\n", "config.sr.t_mc_s must be in [0.001, 10] s, got 1e+300"),
    ("[noise]\nsigma = 1e200\n", "config.noise.sigma must be in [0, 10] m, got 1e+200"),
    ("[noise]\nsigma = nan\n", "config.noise.sigma must be in [0, 10] m, got nan"),
    ("[sr]\nrho_m = inf\n", "config.sr.rho_m must be in [1e-06, 1) (inside E(1)), got inf"),
    (f"[control]\nr_weight = {'9' * 4000}\n", "config.control.r_weight must be in [1e-06, 1e+06]"),
    ("[control.box]\nangle_rad = 3.2\n", "config.control.box.angle_rad must be in [0.001, 1.5] rad"),
    ("[observer]\ndrift_sigma = 0\n", "config.observer.drift_sigma must be in [1e-09, 10]"),
    ("[mission]\nmax_time_s = 86400\n", f"86400 s / 0.001 s = 8.64e+07 plant steps, above the "
                                         f"{MAX_MISSION_PLANT_STEPS:,} a mission may take"),
])
def test_an_absurd_value_names_its_field_value_and_range(tmp_path, text, fragment):
    with pytest.raises(ConfigError) as exc:
        load_config(_write(tmp_path, "bad.toml", text))
    assert fragment in _one_line(exc)


def test_overrides_are_checked_as_files_are():
    with pytest.raises(ConfigError, match=r"config.noise.sigma must be in \[0, 10\] m"):
        SRMavConfig().replace(noise={"sigma": 1e200})
    with pytest.raises(ConfigError, match="plant steps"):
        SRMavConfig().replace(control={"dt_plant_s": 1e-4}, mission={"max_time_s": 3600.0})
    assert SRMavConfig().replace(control={"dt_plant_s": 1e-4}, mission={"max_time_s": 1000.0}).mission.max_time_s


def test_the_shipped_files_load_unchanged(tmp_path):
    px4 = load_config(EXAMPLES / "px4_sih.toml")
    assert px4.control.box.position_xy_m == 4.0
    assert load_design(EXAMPLES / "px4_sih_design.json", px4).p.shape == (12, 12)
    assert len(CampaignSpec.load(EXAMPLES / "campaign.toml").missions()) == 80
    for kind, files in shipped().items():  # the fuzz's seeds: each loads as it is
        for i, (suffix, text) in enumerate(files):
            assert load_one(kind, _write(tmp_path, f"{kind}{i}{suffix}", text), trace_memory=False).kind == "ok"


def _design_with_p(tmp_path: Path, p) -> Path:
    doc = {**PX4_DESIGN, "p": np.asarray(p, dtype=float).tolist(), "box": None, "sr": {}}
    return _write(tmp_path, "d.json", json.dumps(doc))


def test_the_reference_and_the_authors_p_pass_the_design_bounds(tmp_path):
    for p in [build_design().p, build_design(SRMavConfig(airframe="iris")).p]:
        assert load_design(_design_with_p(tmp_path, p)).p.shape == (12, 12)
    if AUTHORS.exists():
        authors = np.array(json.loads(AUTHORS.read_text())["P"])  # their state order: a permutation, same spectrum
        assert load_design(_design_with_p(tmp_path, authors)).p.shape == (12, 12)


@pytest.mark.parametrize(("p", "fragment"), [
    (1e300 * np.eye(12), "p holds an entry of magnitude 1e+300, above 1e+06"),
    (1e-300 * np.eye(12), f"p's eigenvalues span [1e-300, 1e-300], outside [{P_EIGENVALUE_RANGE[0]:g}, "),
    (np.diag([1e-3] + [1e4] * 11), f"p's condition number 1e+07 is above {P_MAX_CONDITION:g}"),
    (-np.eye(12), "p is not positive definite"),
])
def test_a_design_p_outside_the_bounds_is_refused(tmp_path, p, fragment):
    with pytest.raises(ConfigError) as exc:
        load_design(_design_with_p(tmp_path, p))
    assert fragment in _one_line(exc)


def test_design_levels_take_the_configs_bounds(tmp_path):
    path = _write(tmp_path, "d.json", json.dumps({**PX4_DESIGN, "box": None, "sr": {"t_est_s": 1e300}}))
    with pytest.raises(ConfigError) as exc:
        load_design(path)
    assert "sr.t_est_s must be in [0.001, 100] s, got 1e+300" in _one_line(exc)
    assert SRConfig.__dataclass_fields__["t_est_s"].metadata["bound"].hi == 100.0


# ------------------------------------------------------------------------------------------- the file itself


def _refused(path: Path, loader=load_config, seconds: float = 2.0) -> str:
    start = time.perf_counter()
    with pytest.raises(SRMavError) as exc:
        loader(path)
    assert time.perf_counter() - start < seconds
    return _one_line(exc)


def test_files_are_bounded_before_they_are_parsed(tmp_path):
    assert "larger than" in _refused(_write(tmp_path, "big.toml", "# " + "x" * MAX_FILE_BYTES))
    assert "not a regular file" in _refused(Path("/dev/zero"))
    assert "not a regular file" in _refused(tmp_path)
    os.mkfifo(tmp_path / "fifo.toml")  # no writer: a blocking open would hang
    assert "not a regular file" in _refused(tmp_path / "fifo.toml")
    assert "not UTF-8" in _refused(_write(tmp_path, "latin.toml", b"airframe = '\xe9'\n"))
    assert "does not exist" in _refused(tmp_path / "none.toml")
    assert "embedded null byte" in _refused(Path(str(tmp_path / "a\x00.toml")))
    assert "top level must be a JSON object" in _refused(_write(tmp_path, "list.json", "[1, 2]"))


@pytest.mark.parametrize("text", [
    "[" * 100_000, '{"a":' * 50_000,  # JSON: past the parser's recursion limit
    "[" * 20 + "]" * 20,  # JSON: within it, past MAX_NESTING
])
def test_deep_json_is_one_line(tmp_path, text):
    assert "nests deeper than" in _refused(_write(tmp_path, "deep.json", text))


@pytest.mark.parametrize("text", [
    ".".join(["a"] * 100_000) + " = 1\n",  # tomllib: quadratic, minutes and GBs
    "[" + ".".join(["a"] * 50_000) + "]\n",
    "a = " + "[" * 100_000 + "\n",
    "a = " + "{b = " * 20_000 + "\n",
    "a.b.c.d.e.f.g.h.i.j.k.l.m.n.o.p.q = 1\n",
])
def test_deep_toml_is_refused_before_tomllib_parses_it(tmp_path, text):
    assert f"deeper than {MAX_NESTING}" in _refused(_write(tmp_path, "deep.toml", text), seconds=1.0)


# ----------------------------------------------------------------------------------------- campaign sizes


def _spec(tmp_path: Path, text: str) -> str:
    return _refused(_write(tmp_path, "c.toml", text), CampaignSpec.load)


def test_seeds_are_counted_not_expanded(tmp_path):
    tracemalloc.start()
    try:
        message = _spec(tmp_path, '[campaign]\ngovernors = ["baseline"]\nseeds = "0-999999999"\n')
        assert tracemalloc.get_traced_memory()[1] < 50e6
    finally:
        tracemalloc.stop()
    assert f"holds 1,000,000,000 seeds, more than the {MAX_SEEDS:,} allowed" in message
    assert "wants A-B or N" in _spec(tmp_path, f'[campaign]\ngovernors = ["baseline"]\nseeds = "0-{"9" * 5000}"\n')


def test_a_grid_is_counted_before_it_is_built(tmp_path):
    keys = ["t_mc_s", "t_rb_s", "t_est_s", "rho_s", "rho_m", "rho_terminate", "cp_max_age_s", "step_margin",
            "min_step_fraction"]
    grid = "".join(f"{k} = [{', '.join(['0.1'] * 10)}]\n" for k in keys)
    message = _spec(tmp_path, f'[campaign]\ngovernors = ["baseline"]\n[grid.sr]\n{grid}')
    assert f"the grid has 1,000,000,000 cells, more than the {MAX_CELLS:,}" in message
    message = _spec(tmp_path, '[campaign]\ngovernors = ["baseline", "analytic"]\nseeds = "0-59999"\n')
    assert f"2 cells x 60,000 seeds = 120,000 missions, more than the {MAX_MISSIONS:,}" in message
    assert len(CampaignSpec.from_dict({"campaign": {"governors": ["baseline"], "seeds": "0-99999"}}).seeds) == 100_000


@pytest.mark.parametrize(("text", "fragment"), [
    ('campaign = 5\n', "campaign must be a table"),
    ('[campaign]\ngovernors = ["baseline"]\nnoise_sigma = [1e200]\n', "config.noise.sigma must be in [0, 10] m"),
    ('[campaign]\ngovernors = ["baseline"]\nnoise_sigma = [' + "9" * 400 + ']\n', "must hold float values"),
    ('[campaign]\ngovernors = ["baseline"]\n[grid.sr]\nt_mc_s = [1979-05-27]\n', "[grid.sr] t_mc_s = datetime"),
    ('[campaign]\ngovernors = ["baseline"]\n[grid.sr]\nt_mc_s = [1e300]\n', "config.sr.t_mc_s must be in"),
    ('[campaign]\ngovernors = ["baseline"]\n[config]\nmission = [1]\n', "config.mission must be a table"),
])
def test_spec_values_are_checked_once_each(tmp_path, text, fragment):
    assert fragment in _spec(tmp_path, text)


# --------------------------------------------------------------------------------------------- fuzz, CI-sized


@pytest.mark.parametrize("kind", ["config", "campaign", "design", "airframe"])
def test_mutated_shipped_files_never_raise_anything_else(tmp_path, kind):
    """80 mutants a kind (bench/bench_fuzz_files.py: 10,000): ok or one refusal line, each within 2 s."""
    for i, (suffix, data) in enumerate(mutants(kind, 80, seed=0)):
        path = _write(tmp_path, f"{i}{suffix}", data)
        outcome = load_one(kind, path, time_bound_s=5.0, trace_memory=False)
        assert outcome.kind in ("ok", "refused"), (outcome, data[:200])
        assert outcome.seconds < 2.0, (outcome, data[:200])


FIELDS = [name for name, _, _ in field_bounds()]
HOSTILE = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(min_value=-10**400, max_value=10**400),
                    st.text(max_size=5), st.booleans(), st.none(), st.lists(st.floats(), max_size=4))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.dictionaries(st.sampled_from(FIELDS), HOSTILE, min_size=1, max_size=4))
def test_any_values_load_within_bounds_or_are_refused(tmp_path, values):
    doc: dict = {}
    for name, value in values.items():
        *sections, key = name.split(".")
        node = doc
        for section in sections:
            node = node.setdefault(section, {})
        node[key] = value
    path = _write(tmp_path, "h.json", json.dumps(doc, default=str))
    try:
        config = load_config(path)
    except ConfigError as exc:
        assert "\n" not in str(exc)
        return
    for name, default, bound in field_bounds(config):
        assert all(bound.holds(v) for v in (default if isinstance(default, tuple) else (default,))), name


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.sampled_from(["config", "campaign", "design", "airframe"]), st.integers(min_value=0, max_value=2**32))
def test_random_mutations_are_ok_or_one_line(tmp_path, kind, seed):
    suffix, text = random.Random(seed).choice(shipped()[kind])
    from hostile_files import mutate

    path = _write(tmp_path, f"m{suffix}", mutate(random.Random(seed), kind, suffix, text))
    outcome = load_one(kind, path, time_bound_s=5.0, trace_memory=False)
    assert outcome.kind in ("ok", "refused"), outcome


# -------------------------------------------------------------------------------------------- through the CLI


def test_the_cli_refuses_each_in_one_line_with_exit_2(tmp_path):
    bad_config = _write(tmp_path, "bad.toml", "[mission]\nmax_time_s = 1e300\n")
    spec = _write(tmp_path, "spec.toml", '[campaign]\ngovernors = ["baseline"]\nseeds = "0-999999999"\n')
    design = _design_with_p(tmp_path, 1e-300 * np.eye(12))
    runs = {
        ("fly", "--config", str(bad_config)): "config.mission.max_time_s must be in (0, 86400] s",
        ("campaign", str(spec), "--out", str(tmp_path / "out")): "1,000,000,000 seeds",
        ("companion", "--design", str(design)): "p's eigenvalues span",
    }
    procs = {args: subprocess.Popen([sys.executable, "-m", "sr_mav.cli", *args], stdout=subprocess.PIPE,
                                    stderr=subprocess.PIPE, text=True) for args in runs}
    for args, proc in procs.items():
        out, err = proc.communicate(timeout=120)
        lines = err.strip().splitlines()
        assert proc.returncode == 2 and len(lines) == 1 and runs[args] in lines[0], (args, err)
        assert "Traceback" not in err and out == "", args
    assert not (tmp_path / "out").exists()

