"""``sr-mav eval --plots``: the mission-time distribution of every governor, paper rule and governed side by side."""

from __future__ import annotations

from pathlib import Path

from sr_mav.logs.plot_style import DPI, RHO_M, fixed_layout, new_figure

EVAL_FIGURE = "eval_mission_times.png"
_RULE_COLOURS = {"paper": "tab:blue", "governed": "tab:red"}


def safety_line(stats: dict, criterion: str) -> str:
    """One governor's breaches of the criterion that applies, with their unit: without an attack its MC
    windows above rho_m, under an attack its missions that left E(1)."""
    if criterion == "E(1)":
        return f"{stats['left_safe_set']} of {stats['missions']} missions\nleft E(1)"
    return f"{stats['safety_violations']} MC windows\nabove {RHO_M}"


def eval_times_figure(result: dict):
    """The figure of :func:`plot_eval_times`, unsaved (the tests read its artists)."""
    labels = list(result["governors"])
    stats = [result["governors"][label] for label in labels]
    times = [[r["mission_time_s"] for r in result["runs"] if r["label"] == label and r["reached_goal"]]
             for label in labels]
    rules = [s.get("sc_exit", "paper") for s in stats]
    criterion = result.get("criterion", "E(1)" if result.get("attack", "none") != "none" else "rho_m")
    width = 1.6 * len(labels) + 4.2
    fig = new_figure(figsize=(width, 4.4), dpi=DPI)
    ax = fig.add_subplot()
    boxes = ax.boxplot(times, patch_artist=True, widths=0.55)
    for patch, rule in zip(boxes["boxes"], rules):
        patch.set_facecolor(_RULE_COLOURS.get(rule, "tab:gray"))
        patch.set_alpha(0.45)
    # under each governor: its name, then its breaches of the criterion (the unit named)
    ticks = [f"{label}\n{safety_line(s, criterion)}" for label, s in zip(labels, stats)]
    ax.set_xticks(range(1, len(labels) + 1), ticks, fontsize=8)
    base = result["governors"].get("baseline", {}).get("mission_time_mean_s")
    if base:
        ax.axhline(base, color="tab:blue", ls="--", lw=1, label=f"baseline, paper rule: {base:.1f} s")
        ax.axhline(0.85 * base, color="tab:red", ls=":", lw=1, label=f"15 % below it: {0.85 * base:.1f} s")
    for rule, colour in _RULE_COLOURS.items():
        ax.plot([], [], "s", color=colour, alpha=0.45, label=f"sc_exit = {rule}")
    s0, s1 = result["seeds"]
    ax.set_ylabel("mission time (s)")
    ax.set_title(f"missions that reached the goal: seeds {s0}-{s1}, attack {result['attack']}, "
                 f"noise {result['noise_sigma']:g} m", fontsize=10)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)
    ax.grid(axis="y", alpha=0.3)
    fixed_layout(fig, left=0.75, bottom=0.75, top=0.35, right=2.55)
    return fig


def plot_eval_times(result: dict, path: str | Path) -> str:
    """Box plots of the mission times (reached missions) per governor, coloured by SC exit rule, with the
    paper-rule baseline's mean and 15 % below it as lines, and under each governor its
    breaches of the criterion that applies; returns the path written."""
    eval_times_figure(result).savefig(path, dpi=DPI)
    return str(path)
