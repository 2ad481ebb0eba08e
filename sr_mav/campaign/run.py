"""Running a campaign: its missions on a backend (a process pool, or Ray), each result a JSON line as it
finishes.

``results.jsonl`` in the output folder holds one object per finished mission (its ``id``, ``cell``, ``seed``
and the mission summary). It is appended and flushed line by line, so a killed campaign keeps every mission
that finished; ``resume`` reads it, skips those ids and runs the rest. A cut last line (the kill came while
it was written) is dropped and its mission run again. The same spec gives the same results whatever the
backend and the number of workers: a mission depends only on its cell and seed.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import nullcontext
from pathlib import Path

from sr_mav.backends import Backend
from sr_mav.campaign.spec import CampaignSpec, Mission
from sr_mav.errors import UsageError
from sr_mav.sr.governors import make_governor
from sr_mav.sr.mission import run_mission
from sr_mav.sr.sc_exit import parse_entry

RESULTS = "results.jsonl"
NOT_RESULTS = ("wall_s",)
"""Keys of a results line that depend on the machine, not on the spec."""


def fly_one(spec: CampaignSpec, mission: Mission) -> dict:
    """One mission of the campaign, as its results line."""
    cell = mission.cell
    config = spec.cell_config(cell)
    _, name, rule = parse_entry(cell.governor, config)
    attack = None if cell.attack == "none" else cell.attack
    summary, _ = run_mission(make_governor(name), mission.seed, config.replace(sr={"sc_exit": rule}), attack=attack)
    result = summary.to_dict()
    wall_s = result.pop("wall_s", None)  # not a result: kept apart, for the cost model
    return {"id": mission.id, "cell": cell.key, "seed": mission.seed, **result, "wall_s": wall_s}


def read_results(path: Path) -> tuple[list[dict], int]:
    """(the whole lines of a results file, bytes of a cut last line to drop)."""
    if not path.exists():
        return [], 0
    data = path.read_bytes()
    results, good = [], 0
    for line in data.splitlines(keepends=True):
        if not line.endswith(b"\n"):
            break  # cut by a kill
        try:
            results.append(json.loads(line))
        except ValueError:
            raise UsageError(f"{path} has a damaged line {len(results) + 1}; move it away to start afresh") from None
        good += len(line)
    return results, len(data) - good


def run_campaign(spec: CampaignSpec, out_dir: str | Path, backend: Backend | None = None, resume: bool = False,
                 progress: bool = True) -> list[dict]:
    """Every mission of ``spec`` not yet in ``out_dir/results.jsonl``, on ``backend`` (default: a process
    pool on all cores); returns all results, in spec order. Nothing is written before the backend is up."""
    backend = backend or Backend()
    out = Path(out_dir)
    path = out / RESULTS
    if path.exists() and not resume:
        raise UsageError(f"{path} exists: --resume to finish that campaign, or choose another --out")
    done, cut = read_results(path)
    missions = spec.missions()
    ids = {m.id for m in missions}
    stray = [r["id"] for r in done if r.get("id") not in ids]
    if stray:
        raise UsageError(f"{path} holds missions of another spec (e.g. {stray[0]!r}); use another --out")
    finished = {r["id"] for r in done}
    todo = [m for m in missions if m.id not in finished]
    with backend.open() if todo else nullcontext() as runner:
        out.mkdir(parents=True, exist_ok=True)
        if cut:
            with open(path, "r+b") as fh:
                fh.truncate(path.stat().st_size - cut)
        results = (result for _, result in runner.run(fly_one, spec, todo)) if todo else iter(())
        with open(path, "a", encoding="utf-8") as fh:
            for result in _progress(results, len(todo), len(done), progress):
                fh.write(json.dumps(result) + "\n")
                fh.flush()
                done.append(result)
    order = {m.id: i for i, m in enumerate(missions)}
    return sorted(done, key=lambda r: order[r["id"]])


def _progress(results: Iterator[dict], total: int, already: int, enabled: bool) -> Iterator[dict]:
    """A tqdm bar with the running violations, each against the criterion that applies (``docs/sr.md``,
    "Safety vocabulary"), counted in missions: without attack, missions with an MC window above rho_m; under
    attack, missions that left E(1). A part appears once a mission of its kind has finished."""
    from tqdm import tqdm

    plain = above = attacked = left = 0
    with tqdm(total=total, unit="mission", disable=not enabled, dynamic_ncols=True,
              desc=f"campaign ({already} already done)" if already else "campaign") as bar:
        for result in results:
            if result.get("attack", "none") == "none":
                plain += 1
                above += result["safety_violations"] > 0
            else:
                attacked += 1
                left += bool(result["left_safe_set"])
            bar.set_postfix_str(progress_postfix(plain, above, attacked, left), refresh=False)
            bar.update()
            yield result


def progress_postfix(plain: int, above: int, attacked: int, left: int) -> str:
    """The bar's safety figures: of ``plain`` missions without attack, ``above`` had an MC window above
    rho_m; of ``attacked`` missions, ``left`` left E(1)."""
    parts = []
    if plain:
        parts.append(f"no attack: {above}/{plain} missions with a window above rho_m")
    if attacked:
        parts.append(f"attack: {left}/{attacked} missions left E(1)")
    return "; ".join(parts)
