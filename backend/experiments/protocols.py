"""The paper's section 6 experiments as data: reference angles and the prototype's results.

``paper_tables.json`` (beside this file) holds Tables 2-5 and the ISE of eqs 35-36 as
transcribed from the paper, in degrees, rows joint 1..6, each row [alpha_i, beta_i].
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

STEADY_PROTOCOLS = ("single-joint", "multi-pitch", "multi-yaw", "composite")
PROTOCOLS = STEADY_PROTOCOLS + ("continuous",)
MODES = ("open", "single", "dual")


@lru_cache(maxsize=1)
def paper_tables() -> dict:
    return json.loads((Path(__file__).with_name("paper_tables.json")).read_text())


@dataclass(frozen=True)
class SteadyCase:
    """One row of Tables 2-5: the reference (6, 2) deg and the paper's feedback per mode."""

    protocol: str
    index: int
    reference_deg: np.ndarray
    paper_feedback_deg: dict[str, np.ndarray]


def steady_cases(protocol: str) -> list[SteadyCase]:
    if protocol not in STEADY_PROTOCOLS:
        raise ValueError(f"unknown steady-state protocol {protocol!r}; use one of {', '.join(STEADY_PROTOCOLS)}")
    table = paper_tables()[protocol]
    out = []
    for k, case in enumerate(table["cases"]):
        feedback = {m: np.array([[np.nan if v is None else v for v in row] for row in rows], dtype=float)
                    for m, rows in case["feedback_deg"].items()}
        out.append(SteadyCase(protocol, k, np.array(case["reference_deg"], dtype=float), feedback))
    return out


def paper_ise() -> dict[str, np.ndarray]:
    """ISE of eqs 35-36 per mode ('open', 'dual'), (6, 2)."""
    return {m: np.array(v, dtype=float) for m, v in paper_tables()["continuous"]["ise"].items()}


def caption(protocol: str) -> str:
    return paper_tables()[protocol]["caption"]
