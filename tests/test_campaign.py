"""Campaigns: a spec's grid, its results streamed, resumed after a kill, the same for any worker count."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from sr_mav.backends import Backend
from sr_mav.campaign.run import NOT_RESULTS, RESULTS, read_results, run_campaign
from sr_mav.campaign.spec import CampaignSpec
from sr_mav.errors import UsageError


def same(a: list[dict], b: list[dict]) -> bool:
    """Equal results, but for what depends on the machine (wall time)."""
    def strip(rs):
        return [{k: v for k, v in r.items() if k not in NOT_RESULTS} for r in rs]
    return strip(a) == strip(b)


SHORT = {"mission": {"start": [1.0, 1.0, 1.0], "goal": [1.3, 1.3, 1.3], "max_time_s": 30.0}}


def spec(**campaign) -> CampaignSpec:
    doc = {"campaign": {"governors": ["baseline", "analytic"], "seeds": "0-2"} | campaign, "config": SHORT}
    return CampaignSpec.from_dict(doc)


def test_the_grid_is_every_combination_with_stable_ids():
    s = CampaignSpec.from_dict({"campaign": {"governors": ["baseline"], "attacks": ["none", "hijack"],
                                             "noise_sigma": [0.0, 0.005], "seeds": [3, 4]},
                                "grid": {"sr": {"t_mc_s": [0.2, 0.3]}}, "config": SHORT})
    missions = s.missions()
    assert len(s.cells()) == 8 and len(missions) == 16
    assert len({m.id for m in missions}) == 16
    assert [m.id for m in missions] == [m.id for m in s.missions()]
    assert s.cell_config(s.cells()[-1]).sr.t_mc_s == 0.3


@pytest.mark.parametrize("doc, text", [
    ({"campaign": {"governors": ["nope"]}}, "unknown governor"),
    ({"campaign": {"governors": []}}, "empty"),
    ({"campaign": {"governors": ["baseline"], "attacks": ["gremlin"]}}, "unknown attack"),
    ({"campaign": {"governors": ["baseline"], "seeds": "5-1"}}, "empty range"),
    ({"campaign": {"governors": ["baseline"]}, "grid": {"sr": {"T_nope": [1]}}}, "T_nope"),
    ({"campaign": {"governors": ["early-exit@paper"]}}, "governed only"),
    ({"campaign": {"governors": ["baseline"], "colour": 1}}, "unknown [campaign] key"),
    ({"campaign": {"governors": ["baseline"], "airframes": ["kite"]}}, "unknown airframe 'kite'"),
])
def test_a_bad_spec_is_one_line(doc, text):
    with pytest.raises(UsageError, match=text.replace("[", r"\[")):
        CampaignSpec.from_dict(doc)


def test_airframes_are_a_grid_axis():
    s = spec(airframes=["jmavsim", "iris"], seeds="0")
    cells = s.cells()
    assert [c.airframe for c in cells] == ["jmavsim", "jmavsim", "iris", "iris"]
    assert s.cell_config(cells[-1]).airframe == "iris" and len({c.key for c in cells}) == 4
    assert spec().cells()[0].airframe == "jmavsim"  # the configuration's


def test_results_do_not_depend_on_the_worker_count(tmp_path):
    one = run_campaign(spec(), tmp_path / "one", Backend(workers=1), progress=False)
    two = run_campaign(spec(), tmp_path / "two", Backend(workers=2), progress=False)
    assert same(one, two) and len(one) == 6
    assert all(r["reached_goal"] for r in one)
    assert len((tmp_path / "two" / RESULTS).read_text().splitlines()) == 6


def test_a_killed_campaign_resumes_without_running_a_mission_twice(tmp_path):
    full = run_campaign(spec(), tmp_path / "full", Backend(workers=1), progress=False)
    out = tmp_path / "cut"
    out.mkdir()
    lines = (tmp_path / "full" / RESULTS).read_text().splitlines(keepends=True)
    (out / RESULTS).write_text("".join(lines[:3]) + lines[3][:40])  # three done, the fourth cut mid-line
    with pytest.raises(UsageError, match="--resume"):
        run_campaign(spec(), out, progress=False)
    resumed = run_campaign(spec(), out, Backend(workers=2), resume=True, progress=False)
    assert same(resumed, full)
    results, cut = read_results(out / RESULTS)
    assert cut == 0 and sorted(r["id"] for r in results) == sorted(r["id"] for r in full)
    assert len({r["id"] for r in results}) == len(results)  # no mission twice


def test_a_results_file_of_another_spec_is_refused(tmp_path):
    run_campaign(spec(), tmp_path, Backend(workers=1), progress=False)
    with pytest.raises(UsageError, match="another spec"):
        run_campaign(spec(seeds="7-8"), tmp_path, resume=True, progress=False)


def test_a_spec_file_is_read_and_its_errors_are_one_line(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text('[campaign]\ngovernors = ["baseline"]\nseeds = "0-1"\n[config.mission]\nmax_time_s = 30.0\n')
    assert len(CampaignSpec.load(path).missions()) == 2
    path.write_text("[campaign\n")
    with pytest.raises(UsageError, match="not valid TOML"):
        CampaignSpec.load(path)
    with pytest.raises(UsageError, match="does not exist"):
        CampaignSpec.load(tmp_path / "missing.toml")
    assert json.loads(spec().cells()[0].key)["governor"] == "baseline"


def test_clopper_pearson_gives_the_exact_interval():
    from sr_mav.campaign.report import clopper_pearson

    assert clopper_pearson(0, 20) == (0.0, pytest.approx(1 - 0.025 ** (1 / 20)))  # 0 of 20 seen: <= 16.8 %
    lo, hi = clopper_pearson(20, 20)
    assert hi == 1.0 and lo == pytest.approx(0.025 ** (1 / 20))
    lo, hi = clopper_pearson(5, 10)
    assert lo == pytest.approx(1 - hi) and 0.18 < lo < 0.19


def test_the_report_has_a_row_per_cell_and_the_attack_cost(tmp_path):
    from sr_mav.campaign.report import cell_rows, clopper_pearson, format_rows

    s = spec(governors=["baseline"], attacks=["none", "hijack"], seeds="0-1")
    rows = cell_rows(s, run_campaign(s, tmp_path, Backend(workers=2), progress=False))
    assert [r["cell"]["attack"] for r in rows] == ["none", "hijack"]
    assert all(r["missions"] == 2 for r in rows)
    none, hijack = rows
    assert none["attack_time_cost_s"] is None
    assert hijack["attack_time_cost_s"] == pytest.approx(hijack["mission_time_mean_s"] - none["mission_time_mean_s"])
    assert none["violation_rate_ci"][0] == 0.0 or none["missions_with_violation"] > 0
    # each cell's violation is its own criterion: a window above rho_m without attack, E(1) under attack
    assert (none["criterion"], hijack["criterion"]) == ("rho_m", "E(1)")
    assert none["missions_with_violation"] == none["missions_above_rho_m"] == 0
    assert hijack["missions_above_rho_m"] == 2 and hijack["windows_above_rho_m"] > 2  # the attack's effect
    assert hijack["missions_with_violation"] == hijack["left_safe_set"] == 0  # never left E(1)
    assert hijack["violation_rate_ci"] == list(clopper_pearson(0, 2))
    table = format_rows(rows).splitlines()
    assert "missions violating" in table[0] and "MC windows above rho_m" in table[0] and "viol." not in table[0]
    assert " window above rho_m " in table[1] and " 0/2 " in table[1]
    assert " left E(1) " in table[2] and " 0/2 " in table[2]
    assert f"{hijack['windows_above_rho_m']} (attack's effect)" in table[2]
    assert table[3].startswith("violation: without attack, a mission with an MC window above rho_m; under attack")


def test_the_progress_bar_counts_missions_against_the_criterion_that_applies(capsys):
    from sr_mav.campaign.run import _progress, progress_postfix

    assert progress_postfix(40, 1, 40, 0) == ("no attack: 1/40 missions with a window above rho_m; "
                                              "attack: 0/40 missions left E(1)")
    assert progress_postfix(3, 0, 0, 0) == "no attack: 0/3 missions with a window above rho_m"
    assert progress_postfix(0, 0, 2, 1) == "attack: 1/2 missions left E(1)"
    lines = [{"attack": "none", "safety_violations": 0, "left_safe_set": False},
             {"attack": "hijack", "safety_violations": 54, "left_safe_set": False}]
    assert list(_progress(iter(lines), 2, 0, enabled=True)) == lines
    bar = capsys.readouterr().err.replace("\r", "\n").strip().splitlines()[-1]
    assert bar.endswith("no attack: 0/1 missions with a window above rho_m; attack: 0/1 missions left E(1)]"), bar
    assert "violations=" not in bar


def test_the_command_runs_resumes_and_refuses_in_one_line(tmp_path):
    import subprocess
    import sys

    def sr_mav(*args):
        return subprocess.run([sys.executable, "-m", "sr_mav.cli", "campaign", *args], capture_output=True,
                              text=True, timeout=240)

    path = tmp_path / "c.toml"
    path.write_text('[campaign]\ngovernors = ["baseline"]\nseeds = "0-1"\n'
                    "[config.mission]\nstart = [1.0, 1.0, 1.0]\ngoal = [1.3, 1.3, 1.3]\nmax_time_s = 30.0\n")
    out = sr_mav(str(path), "--out", str(tmp_path / "o"), "--json")
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert report["missions"] == 2 and report["cells"][0]["reached"] == 2
    assert json.loads((tmp_path / "o" / "report.json").read_text()) == report
    assert [Path(p).name for p in report["plots"]] == ["mission_times.png", "max_pnorm_mc.png"]  # no T_MC grid
    assert all(Path(p).read_bytes().startswith(b"\x89PNG") for p in report["plots"])
    again = sr_mav(str(path), "--out", str(tmp_path / "o"))
    assert again.returncode == 2 and "--resume" in again.stderr and len(again.stderr.strip().splitlines()) == 1
    resumed = sr_mav(str(path), "--out", str(tmp_path / "o"), "--resume", "--json", "--no-plots")
    assert resumed.returncode == 0 and json.loads(resumed.stdout)["missions"] == 2
    assert "plots" not in json.loads(resumed.stdout)
    assert len((tmp_path / "o" / RESULTS).read_text().splitlines()) == 2
    path.write_text('[campaign]\ngovernors = ["warp"]\n')
    bad = sr_mav(str(path), "--out", str(tmp_path / "p"))
    assert bad.returncode == 2 and "unknown governor 'warp'" in bad.stderr and "Traceback" not in bad.stderr


def test_the_example_spec_is_a_valid_campaign():
    from pathlib import Path

    example = Path(__file__).resolve().parents[1] / "docs" / "examples" / "campaign.toml"
    s = CampaignSpec.load(example)
    assert len(s.cells()) == 8 and len(s.missions()) == 80
