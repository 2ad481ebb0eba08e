"""``sr-mav eval --plots``: the mission-time distribution of every governor, paper rule and governed side by side."""

from __future__ import annotations

from pathlib import Path

EVAL_FIGURE = "eval_mission_times.png"
_RULE_COLOURS = {"paper": "tab:blue", "governed": "tab:red"}


def plot_eval_times(result: dict, path: str | Path) -> str:
    """Box plots of the mission times (reached missions) per governor, coloured by SC exit rule, with the
    paper-rule baseline's mean and the bound for any safe governor as lines; returns the path written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = list(result["governors"])
    times = [[r["mission_time_s"] for r in result["runs"] if r["label"] == label and r["reached_goal"]]
             for label in labels]
    rules = [result["governors"][label].get("sc_exit", "paper") for label in labels]
    fig, ax = plt.subplots(figsize=(1.4 * len(labels) + 2.5, 4.2))
    boxes = ax.boxplot(times, patch_artist=True, widths=0.55)
    for patch, rule in zip(boxes["boxes"], rules):
        patch.set_facecolor(_RULE_COLOURS.get(rule, "tab:gray"))
        patch.set_alpha(0.45)
    ax.set_xticks(range(1, len(labels) + 1), labels, rotation=20, ha="right")
    base = result["governors"].get("baseline", {}).get("mission_time_mean_s")
    if base:
        ax.axhline(base, color="tab:blue", ls="--", lw=1, label=f"baseline, paper rule: {base:.1f} s")
        ax.axhline(0.85 * base, color="tab:red", ls=":", lw=1, label=f"15 % below it: {0.85 * base:.1f} s")
    for rule, colour in _RULE_COLOURS.items():
        ax.plot([], [], "s", color=colour, alpha=0.45, label=f"sc_exit = {rule}")
    viol = [result["governors"][label]["safety_violations"] for label in labels]
    for i, v in enumerate(viol, start=1):
        ax.annotate(f"{v} > rho_m", (i, ax.get_ylim()[0]), xytext=(0, 4), textcoords="offset points",
                    ha="center", fontsize=7)
    s0, s1 = result["seeds"]
    ax.set_ylabel("mission time (s)")
    ax.set_title(f"seeds {s0}-{s1}, attack {result['attack']}, noise {result['noise_sigma']:g} m "
                 "(annotated: MC windows above rho_m)", fontsize=9)
    ax.legend(fontsize=7, loc="upper right")
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return str(path)
