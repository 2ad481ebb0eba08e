"""What ``sr-mav report`` prints and writes: the SR audit as text, and ``--out``'s files.

The summary and the audit come from :mod:`sr_mav.logs.report` (one pass over the log); here they become
the text table of :func:`format_audit`, ``audit.csv`` (columns: :data:`sr_mav.logs.audit_rows.CSV_COLUMNS`),
and the paper's figures of the flight, drawn by a forked :class:`FigureWorker` while the parent reads
the log (the CLI writes ``summary.json``). Nothing is ever overwritten without ``--force``.
"""

from __future__ import annotations

import os
import pickle
import sys
import traceback
from pathlib import Path
from types import SimpleNamespace

from sr_mav.errors import UsageError
from sr_mav.logs.audit_rows import CSV_COLUMNS, SAFETY_KINDS, csv_value
from sr_mav.logs.report import LogTraces

AUDIT_CSV = "audit.csv"
SUMMARY_JSON = "summary.json"


def _num(value, spec: str = ".5f") -> str:
    return "-" if value is None else format(value, spec)


def _flag(ok) -> str:
    return "-" if ok is None else ("ok" if ok else "NO")


def short_number(value, key: str = "") -> str:
    """A number for the text output (JSON keeps full precision): a duration (``*_s``) to 10 ms, an integer
    as is, any other float to 4 significant digits."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return str(value)
    if isinstance(value, int):
        return str(value)
    if key.endswith("_s"):
        return f"{value:.2f}"
    return f"{value:.4g}"


def _summary_note(key: str, value, attacked: bool) -> str | None:
    """What a safety key of the summary counts (``docs/sr.md``, "Safety vocabulary"); the key stays the JSON
    contract's."""
    if isinstance(value, bool) and key == "left_safe_set":
        return "LEFT E(1): a safety violation" if value else "never left E(1)"
    if isinstance(value, bool) or not isinstance(value, int) or not key.startswith("safety_violations"):
        return None
    where = " on truth" if key.endswith("_truth") else ""
    if attacked:
        return f"MC windows above rho_m{where}: the attack's expected effect; under attack the criterion is E(1)"
    return f"MC windows above rho_m{where}"


def format_summary(summary: dict) -> str:
    """The mission summary as ``key  value`` lines, every number short (:func:`short_number`), the safety
    keys with what they count."""
    width = max((len(k) for k in summary), default=0)
    attacked = summary.get("attack", "none") not in ("none", None)
    lines = []
    for k, v in summary.items():
        text = ("{" + ", ".join(f"{kk}: {short_number(vv, kk)}" for kk, vv in v.items()) + "}"
                if isinstance(v, dict) else short_number(v, k))
        note = _summary_note(k, v, attacked)
        lines.append(f"{k:<{width}}  {text}" + (f"  ({note})" if note else ""))
    return "\n".join(lines)


def _label(finding: dict) -> str:
    """A finding as the text names it: a protocol violation (the SR steps), a safety violation (the state
    against the criterion that applies), the attack's expected effect (an attacked MC window above rho_m),
    or a notice."""
    if finding["kind"] == "mc_max_attacked":
        return "attack's effect"
    if finding["severity"] != "violation":
        return "notice"
    if finding["kind"] not in SAFETY_KINDS:
        return "protocol violation"
    return "safety violation"


def safety_figures(audit: dict) -> dict:
    """The audit's safety, against the criterion that applies: ``effect``, attacked MC windows above rho_m
    (the attack's expected effect; their B point within rho_m); ``above``, the other MC windows above rho_m
    (violations: no attack in the window, or a B point above rho_m); ``left``, E(1) exits."""
    rows = audit["rows"]
    attacked = {r["cycle"] for r in rows if r.get("attack")}
    out = [r for r in rows if r["mc_ok"] is False]
    effect = {r["cycle"] for r in out if r["cycle"] in attacked and r["b_ok"] is not False}
    return {"attacked": attacked, "windows": sum(r["mc_ok"] is not None for r in rows), "effect": len(effect),
            "effect_cycles": effect, "above": len(out) - len(effect),
            "left": audit["violations"].get("left_safe_set", 0), "b_above": sum(r["b_ok"] is False for r in rows)}


def _safety_line(f: dict) -> str:
    stay = "LEFT E(1)" if f["left"] else "stayed in E(1)"
    if not f["attacked"]:
        b = f" (of them with a B point above rho_m: {f['b_above']})" if f["b_above"] else ""
        return (f"safety, no attack (a violation is an MC window above rho_m): {f['above']} of {f['windows']} MC "
                f"windows above rho_m{b}; the state {stay}")
    line = (f"safety under attack (a violation is leaving E(1)): the state {stay}; {f['effect']} of "
            f"{len(f['attacked'])} attacked MC windows above rho_m, the attack's expected effect")
    if f["above"]:
        line += (f"; {f['above']} MC windows above rho_m not explained by the attack (no attack in the window, "
                 f"or a B point above rho_m): safety violations")
    return line


def format_audit(audit: dict, max_rows: int = 12) -> str:
    """The audit as text: the timing checked against, one row per cycle (the first ``max_rows`` and
    every cycle with a finding), the findings, and a one-line verdict."""
    t = audit["timing"]
    lines = [(f"SR audit: {audit['cycles']} cycles ({audit['complete_cycles']} complete); checked against "
              f"T_est {t['n_est']}, T_MC {t['n_mc']}, T_RB {t['n_rb']} ticks of {t['dt_control_s'] * 1000:g} ms, "
              f"protected margin {t['protected_margin_ticks']} ticks, rho_s {t['rho_s']:g}, rho_m {t['rho_m']:g}; "
              f"first SC from tick {audit['mission_start_tick']} ({audit['mission_start_from']})")]
    head = (f"{'cycle':>5} {'t_start':>8} {'SC s':>6} {'MC s':>5} {'RB s':>5} {'T_est':>5} {'SC test':>8} "
            f"{'cond':>4} {'B':>8} {'MC max':>8} {'<=rho_m':>7} {'rollback':>9}  findings")
    lines.append(head)
    rows = audit["rows"]
    figures = safety_figures(audit)
    skipped = 0

    def more(n: int) -> None:
        if n:
            lines.append(f"  ... {n} more cycle{'s' if n > 1 else ''} without findings (all in --json and audit.csv)")

    for i, r in enumerate(rows):
        if i >= max_rows and not r["findings"] and r["complete"]:
            skipped += 1
            continue
        more(skipped)
        skipped = 0
        safe = None if r["b_ok"] is None and r["mc_ok"] is None else bool(r["b_ok"] is not False and r["mc_ok"])
        extra = ",".join(r["findings"]) or "-"
        if not r["complete"]:
            cut = "" if r["cut_at_tick"] is None else f" (log cut at tick {r['cut_at_tick']})"
            extra = "incomplete" + cut + ("" if extra == "-" else ", " + extra)
        lines.append(f"{r['cycle']:>5} {_num(r['t_start_s'], '.2f'):>8} {_num(r['sc_s'], '.2f'):>6} "
                     f"{_num(r['mc_s'], '.2f'):>5} {_num(r['rb_s'], '.2f'):>5} {_flag(r['t_est_ok']):>5} "
                     f"{_num(r['sc_test_pnorm']):>8} {_flag(r['sc_condition_ok']):>4} {_num(r['b_point']):>8} "
                     f"{_num(r['mc_max']):>8} {_flag(safe):>7} {r['rollback_by'] or '-':>9}  {extra}")
    more(skipped)
    if audit["finish"] is not None:
        f = audit["finish"]
        lines.append(f"finish at tick {f['tick']}: SC {f['sc_ticks']} ticks ({_flag(f['t_est_ok'])}), "
                     f"SC test {_num(f['sc_test_pnorm'])} ({_flag(f['sc_condition_ok'])})")
    for f in audit["findings"]:
        lines.append(f"  {_label(f):<18} tick {f['tick']} (t {f['t_s']:.2f} s)"
                     + (f", cycle {f['cycle']}" if f["cycle"] is not None else "") + f": {f['kind']}"
                     + (f" ({f['detail']})" if f["detail"] else ""))
    if audit["findings_total"] > len(audit["findings"]):
        lines.append(f"  ... {audit['findings_total'] - len(audit['findings'])} more findings (counted below)")

    def counts(d: dict) -> str:
        return ", ".join(f"{k} x{v}" for k, v in sorted(d.items())) or "none"

    protocol = {k: v for k, v in audit["violations"].items() if k not in SAFETY_KINDS}
    notices = {k: v for k, v in audit["notices"].items() if k != "mc_max_attacked"}  # the safety line counts those
    lines.append(f"protocol violations: {counts(protocol)}; notices: {counts(notices)}; "
                 f"protected-timer firings: {audit['protected_timer_firings']}")
    lines.append(_safety_line(figures))
    safe = not (figures["above"] or figures["left"])
    if audit["clean"]:
        verdict = "CLEAN: every cycle followed the SR protocol, no MC window above rho_m"
    elif not protocol and safe:
        verdict = ("OK: the SR protocol followed, the state in E(1) under attack" if figures["effect"] else
                   "OK: no violation") + (" (notices only)" if notices else "")
    else:
        broken = [what for what, bad in (("PROTOCOL VIOLATIONS", protocol), ("SAFETY VIOLATIONS", not safe)) if bad]
        verdict = " and ".join(broken) + " (see above)"
    if audit["truncated"]:
        verdict += ("; the log is TRUNCATED"
                    + (": the last cycle is incomplete" if audit["last_cycle_incomplete"] else ""))
    lines.append(verdict)
    return "\n".join(lines)


def output_files(out_dir: str | Path, names: tuple[str, ...] | None = None) -> list[Path]:
    """The files ``--out`` writes: ``names`` (ending with ``audit.csv``, ``summary.json``), by default an FC
    log's: the paper's figures, ``audit.csv``, ``summary.json``."""
    from sr_mav.logs.plots import FIGURES

    out = Path(out_dir)
    return [out / name for name in (names or (*FIGURES, AUDIT_CSV, SUMMARY_JSON))]


def check_out_dir(out_dir: str | Path, force: bool, names: tuple[str, ...] | None = None) -> list[Path]:
    """The target files (:func:`output_files`); a one-line error if ``out_dir`` is a file or, without
    ``force``, a target exists."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} is not a folder")
    files = output_files(out, names)
    existing = [p.name for p in files if p.exists()]
    if existing and not force:
        raise UsageError(f"{out} already holds {', '.join(existing)}; sr-mav report never overwrites "
                         f"(use --force or another --out)")
    return files


def write_audit_csv(path: Path, audit: dict, force: bool = False, columns: tuple[str, ...] = CSV_COLUMNS) -> None:
    """One row per audited cycle; ``columns``: the FC audit's, or the companion audit's."""
    import csv

    with open(path, "w" if force else "x", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(columns)
        for row in audit["rows"]:
            w.writerow([csv_value(row[c]) for c in columns])


class FigureWorker:
    """``report --out``: a forked child imports matplotlib (a third of a second) while this process reads
    the log, then draws the figures of what it is sent (:func:`write_figures`, two at a time). Without
    fork or a second CPU, :meth:`draw` draws here."""

    def __init__(self) -> None:
        from sr_mav.logs.plots import can_fork_helpers  # plots imports matplotlib only to draw

        self.pid: int | None = None
        if not can_fork_helpers():
            return
        job_r, self._job_w = os.pipe()
        self._files_r, files_w = os.pipe()
        pid = os.fork()
        if pid == 0:
            os.close(self._job_w)
            os.close(self._files_r)
            self._child(job_r, files_w)
        os.close(job_r)
        os.close(files_w)
        self.pid = pid

    @staticmethod
    def _child(job_r: int, files_w: int) -> None:
        code = 1
        try:
            from sr_mav.logs.plots import import_matplotlib

            import_matplotlib()  # what this child is for: the import, while the parent reads the log

            with os.fdopen(job_r, "rb") as fh:
                job = fh.read()
            if job:  # empty: the parent gave up (a bad log)
                files = write_figures(*pickle.loads(job))
                with os.fdopen(files_w, "wb") as fh:
                    fh.write(pickle.dumps(files))
            code = 0
        except BaseException:  # noqa: BLE001 - reported; the parent draws the figures itself then
            traceback.print_exc()
        finally:
            sys.stderr.flush()
            os._exit(code)

    def draw(self, out_dir: Path, summary: dict, traces: LogTraces, log: dict) -> list[str]:
        """The figures, drawn by the child (or here, if there is none or it failed: errors raise here)."""
        if self.pid is None:
            return write_figures(out_dir, summary, traces, log)
        slim = {k: log[k] for k in ("metadata", "companion", "events")}
        try:
            with os.fdopen(self._job_w, "wb") as fh:
                fh.write(pickle.dumps((out_dir, summary, traces, slim)))
        except BrokenPipeError:
            pass  # the child died; drawn here below
        with os.fdopen(self._files_r, "rb") as fh:
            files = fh.read()
        _, status = os.waitpid(self.pid, 0)
        self.pid = None
        if status == 0 and files:
            return pickle.loads(files)
        return write_figures(out_dir, summary, traces, log)

    def cancel(self) -> None:
        """No figures after all (the log was refused): the child sees the pipe close and exits."""
        if self.pid is not None:
            os.close(self._job_w)
            os.close(self._files_r)
            os.waitpid(self.pid, 0)
            self.pid = None


def write_figures(out_dir: Path, summary: dict, traces: LogTraces, log: dict) -> list[str]:
    """The paper's figures (:mod:`sr_mav.logs.plots`) of the logged flight; none without per-tick samples."""
    if len(traces) < 2:
        return []
    from sr_mav.config import SRMavConfig
    from sr_mav.logs.log_reader import logged_config
    from sr_mav.logs.plots import Run
    from sr_mav.logs.plots import write_figures as draw

    meta = log["metadata"]
    config = SRMavConfig().replace(**logged_config(meta))
    dt = config.control.dt_control_s
    comp = log["companion"]
    finish = comp.get("SR_END") if comp.get("SR_DONE") else None
    trace = traces.mission_trace(log["events"], dt, finish)
    mission_time = summary["mission_time_s"] if summary["mission_time_s"] is not None else len(trace.pnorm) * dt
    outcome = SimpleNamespace(mission_time_s=mission_time, cycles=summary["cycles"], terminated=summary["terminated"],
                              reached_goal=summary["reached_goal"], b_point_mean=summary["b_point_mean"])
    run = Run(summary["governor"] or "flight", outcome, trace)
    attack = summary["attack"] if summary["attack"] != "none" else None
    return draw(out_dir, [run], config, summary["seed"], attack)
