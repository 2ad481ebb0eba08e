"""The file fuzz's generator and harness, shared by ``tests/test_hostile_files.py`` (CI-sized) and
``bench/bench_fuzz_files.py`` (10,000 files a kind).

:func:`mutants` turns the shipped configuration, campaign spec, design and airframe files into hostile ones (numbers
replaced by extreme values, NaN, inf, strings and huge ints; keys dropped or renamed; deep nesting, long
dotted keys, huge arrays; truncation, byte flips; whole matrices and levels replaced in a design), each
written to a real file; :func:`load_one` loads one in-process as the CLI would, under a time bound, and
classifies the outcome: ``ok``, ``refused`` (an :class:`~sr_mav.errors.SRMavError`: one line, exit 2),
``traceback`` (any other exception) or ``hang``.
"""

from __future__ import annotations

import json
import random
import re
import signal
import time
import tracemalloc
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from sr_mav.campaign.spec import CampaignSpec
from sr_mav.config import SRMavConfig, load_config
from sr_mav.control.design import build_design
from sr_mav.control.design_file import load_design
from sr_mav.errors import SRMavError
from sr_mav.vehicle.airframe import load_airframe

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "docs" / "examples"
AIRFRAMES = ROOT / "sr_mav" / "vehicle" / "airframes"

FULL_SPEC = """\
[campaign]
governors = ["baseline", "analytic", "early-exit@governed"]
attacks = ["none", "hijack"]
noise_sigma = [0.005, 0.01]
airframes = ["jmavsim", "iris"]
seeds = "0-9"

[grid.sr]
t_mc_s = [0.2, 0.3]
rho_s = [0.0012]

[config.mission]
max_time_s = 300.0
goal = [4.0, 4.0, 4.0]
"""
"""Every key a spec may have (docs/campaign.md's example), so mutations reach each of them."""

EXTREMES = ("1e300", "-1e300", "1e-300", "1e999", "-1e999", "nan", "inf", "-inf", "NaN", "Infinity", "0", "-0.0",
            "-1", "2", "1e6", '"x"', '""', "true", "[]", "{}", "[1e300, 0, 0]", "9" * 400, "9" * 5000, "0-999999999",
            '"0-999999999"', "1979-05-27", '"\\u0000"', '"' + "x" * 300_000 + '"')
"""What a number is replaced by (valid and invalid syntax for either format)."""
_NUMBER = re.compile(r"(?<![\w.])-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?(?![\w.])")
_KEY = re.compile(r"^(\s*\"?)([A-Za-z_][\w]*)(\"?\s*[=:])", re.M)
_VALUE = re.compile(r"(=|:)\s*([^\n,{]+)")


def shipped() -> dict[str, list[tuple[str, str]]]:
    """The seed files of each kind as ``(suffix, text)``: the repository's examples and one file with every field."""
    every_field = json.dumps(SRMavConfig().to_dict(), indent=1)
    return {
        "config": [(".toml", (EXAMPLES / "px4_sih.toml").read_text()), (".json", every_field),
                   (".toml", "airframe = \"iris\"\n[noise]\nsigma = 0.01\n[sr]\nt_mc_s = 0.1\n")],
        "campaign": [(".toml", (EXAMPLES / "campaign.toml").read_text()), (".toml", FULL_SPEC)],
        "design": [(".json", (EXAMPLES / "px4_sih_design.json").read_text())],
        "airframe": [(".json", (AIRFRAMES / f"{name}.json").read_text()) for name in ("jmavsim", "iris")],
    }


def _replace_number(rng: random.Random, text: str) -> str:
    spans = [m.span() for m in _NUMBER.finditer(text)]
    if not spans:
        return text
    for a, b in sorted(rng.sample(spans, min(len(spans), rng.choice((1, 1, 2, 5)))), reverse=True):
        text = text[:a] + rng.choice(EXTREMES) + text[b:]  # from the end: the earlier spans stay valid
    return text


def _key_edit(rng: random.Random, text: str) -> str:
    keys = list(_KEY.finditer(text))
    if not keys:
        return text
    m = rng.choice(keys)
    if rng.random() < 0.5:  # drop the whole line
        end = text.find("\n", m.start())
        return text[:m.start()] + (text[end:] if end >= 0 else "")
    return text[:m.start(2)] + rng.choice((m.group(2) + "x", m.group(2).upper(), "", "a.b.c", "\\n")) + text[m.end(2):]


def _nest(rng: random.Random, text: str, suffix: str) -> str:
    depth = rng.choice((17, 40, 1000, 100_000))
    m = rng.choice(list(_VALUE.finditer(text)) or [None])
    value = "[" * depth + "1" + "]" * depth if rng.random() < 0.5 else (
        ('{"a":' * depth + "1" + "}" * depth) if suffix == ".json" else "{a = " * depth + "1" + "}" * depth)
    if m is None:
        return value
    return text[:m.start(2)] + value + text[m.end(2):]


def _dotted_key(rng: random.Random, text: str, suffix: str) -> str:
    n = rng.choice((17, 100, 2000, 100_000))
    if suffix == ".json":
        return '{"a":' * min(n, 100_000) + "1" + "}" * min(n, 100_000)
    return text + "\n" + rng.choice(("", "[")) + ".".join(["a"] * n) + rng.choice((" = 1\n", "]\nx = 1\n"))


def _huge_array(rng: random.Random, text: str) -> str:
    n = rng.choice((13, 1000, 100_000))
    m = rng.choice(list(_VALUE.finditer(text)) or [None])
    value = "[" + ", ".join([rng.choice(("1e300", "0.2", "1", '"x"'))] * n) + "]"
    return value if m is None else text[:m.start(2)] + value + text[m.end(2):]


def _truncate(rng: random.Random, text: str) -> str:
    return text[:rng.randrange(len(text) + 1)]


def _flip_bytes(rng: random.Random, data: bytes) -> bytes:
    out = bytearray(data)
    for _ in range(rng.choice((1, 2, 8, 64))):
        if out:
            out[rng.randrange(len(out))] ^= 1 << rng.randrange(8)
    return bytes(out)


def _design_structure(rng: random.Random, text: str) -> str:
    """Whole fields of a design replaced: P by c I, a scaled or skewed P, extreme levels, other shapes."""
    doc = json.loads(text)
    n = len(doc["p"])
    scale = rng.choice((1e300, 1e-300, 1e7, 1e-7, -1.0, 0.0, 1e3))
    key = rng.choice(("p", "p", "a_c", "a_d", "sr", "dt_s", "box", "source", "version", "state_order", "c"))
    if key == "p":
        choice = rng.random()
        if choice < 0.4:
            doc["p"] = [[scale if i == j else 0.0 for j in range(n)] for i in range(n)]
        elif choice < 0.7:
            doc["p"] = [[v * scale for v in row] for row in doc["p"]]
        else:
            doc["p"][0][0] *= rng.choice((1e8, 1e-8, 1e12))
    elif key == "sr":
        doc["sr"] = {rng.choice(("rho_s", "rho_m", "t_est_s", "x")): rng.choice((1e300, 1e-300, 0.5, 2, -1, "a", None))
                     for _ in range(rng.choice((1, 2, 3)))}
    elif key in ("a_c", "a_d"):
        doc[key] = rng.choice(([[scale] * n] * n, [[0.0] * (n - 1)] * n, "x", None, [[1e308] * n] * n))
    else:
        doc[key] = rng.choice((scale, -scale, "x", None, [], {}, [0.0] * 13, 10**400, True))
    return json.dumps(doc, allow_nan=True, default=str)


def mutate(rng: random.Random, kind: str, suffix: str, text: str) -> bytes:
    """One hostile file of ``kind`` from a shipped ``text``."""
    ops: list[Callable[[], str]] = [
        lambda: _replace_number(rng, text), lambda: _replace_number(rng, text), lambda: _key_edit(rng, text),
        lambda: _nest(rng, text, suffix), lambda: _dotted_key(rng, text, suffix), lambda: _huge_array(rng, text),
        lambda: _truncate(rng, text),
    ]
    if kind == "design":
        ops += [lambda: _design_structure(rng, text)] * 3
    if rng.random() < 0.15:
        return _flip_bytes(rng, text.encode())
    out = rng.choice(ops)()
    if rng.random() < 0.2:  # a second mutation on top
        out = _replace_number(rng, out) if rng.random() < 0.5 else _key_edit(rng, out)
    return out.encode("utf-8", "surrogatepass")


def mutants(kind: str, count: int, seed: int) -> Iterator[tuple[str, bytes]]:
    """``count`` hostile files of ``kind`` as ``(suffix, bytes)``, the same for the same seed."""
    rng = random.Random(f"{kind}/{seed}")
    seeds = shipped()[kind]
    for _ in range(count):
        suffix, text = rng.choice(seeds)
        yield suffix, mutate(rng, kind, suffix, text)


PX4_CONFIG = load_config(EXAMPLES / "px4_sih.toml")
"""The configuration the shipped design was identified with (its safety box)."""
LOADERS: dict[str, Callable[[Path], object]] = {
    "config": load_config,
    "campaign": CampaignSpec.load,
    "design": lambda path: load_design(path, PX4_CONFIG),
    "airframe": lambda path: load_airframe(str(path)),
    "config+design": lambda path: build_design(load_config(path)),
}
"""What the CLI calls on each kind of file (``--config``, ``sr-mav campaign SPEC``, ``companion --design``, a
config's ``airframe = "PATH.json"``); ``config+design`` also builds the loaded configuration's design (LQR,
observer, the safe-set programs), as every command that flies does."""


class Hang(Exception):
    """A load that took longer than its time bound."""


@contextmanager
def _time_bound(seconds: float):
    def on_alarm(signum, frame):
        raise Hang()

    previous = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


@dataclass
class Outcome:
    kind: str  # ok, refused, multiline (a refusal of more than one line), traceback, hang
    message: str
    seconds: float
    peak_bytes: int


def load_one(kind: str, path: Path, time_bound_s: float = 10.0, trace_memory: bool = True) -> Outcome:
    """Load ``path`` as the CLI would, within ``time_bound_s``; the peak of Python allocations during the load."""
    if trace_memory:
        tracemalloc.reset_peak()
    start = time.perf_counter()
    try:
        with _time_bound(time_bound_s):
            LOADERS[kind](path)
        result, message = "ok", ""
    except Hang:
        result, message = "hang", ""
    except SRMavError as exc:
        result, message = ("refused" if "\n" not in str(exc) else "multiline"), str(exc)
    except Exception as exc:  # noqa: BLE001 - exactly what the fuzz counts
        result, message = "traceback", f"{type(exc).__name__}: {str(exc)[:200]}"
    seconds = time.perf_counter() - start
    peak = tracemalloc.get_traced_memory()[1] if trace_memory else 0
    return Outcome(result, message, seconds, peak)
