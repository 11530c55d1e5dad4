"""The thesis' Tables 5.1 (fixed start) and 5.2 (random start): 3D runs, 1000 training episodes
(PPO 984), as distilled in shared/spec/KFRL.md section 7.

"Avg elapsed" is the thesis' per-episode duration; its unit is not stated (seconds is the likely
reading). ``success_x_avg_reward`` is derived here (the thesis' last column is their product).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ThesisRow:
    run: str  # e.g. "RSP_DG_SAC"
    total_episodes: int
    goal_reached: int
    avg_elapsed: float
    avg_reward_per_step: float
    success_rate: float

    @property
    def success_x_avg_reward(self) -> float:
        return self.success_rate * self.avg_reward_per_step

    @property
    def table(self) -> str:
        """"5.1" (FSP) or "5.2" (RSP)."""
        return "5.1" if self.run.startswith("FSP") else "5.2"


# Tables 5.1 (FSP) and 5.2 (RSP) as the thesis prints them (episodes: 984 for PPO, else 1000).
_TABLES = """
run          goal_reached  avg_elapsed  avg_reward_per_step  success_rate
FSP_SG_DDPG  432            6.768       0.778                0.432
FSP_SG_SAC   990            9.223       0.709                0.990
FSP_SG_PPO   886            0.640       0.795                0.900
FSP_DG_DDPG  770           10.801       0.997                0.770
FSP_DG_SAC   944           20.647       0.694                0.944
FSP_DG_PPO   802            1.986       0.743                0.815
RSP_SG_DDPG  941            5.475       1.038                0.941
RSP_SG_SAC   994            9.688       0.752                0.994
RSP_SG_PPO   822            0.721       0.805                0.835
RSP_DG_DDPG  414           14.652       0.743                0.414
RSP_DG_SAC   759           34.967       0.542                0.759
RSP_DG_PPO   726            2.327       0.746                0.738
"""


def _parse(text: str) -> tuple[ThesisRow, ...]:
    lines = [ln.split() for ln in text.strip().splitlines()[1:]]
    return tuple(
        ThesisRow(run, 984 if run.endswith("_PPO") else 1000, int(goal), float(elapsed),
                  float(rps), float(success))
        for run, goal, elapsed, rps, success in lines
    )


THESIS_ROWS: tuple[ThesisRow, ...] = _parse(_TABLES)

BY_RUN: dict[str, ThesisRow] = {r.run: r for r in THESIS_ROWS}


def thesis_row(thesis_scenario: str, algo: str) -> ThesisRow | None:
    """``thesis_row("RSP_DG", "sac")``; None for runs the thesis did not report (2D, TD3, DQN)."""
    return BY_RUN.get(f"{thesis_scenario}_{algo.upper()}")
