"""Experiments: the (env x frame x seed) grids behind the paper's two tables and the closed
loop, their runner and their summaries (``hevbook experiment perception|marl|loop``)."""

from .cost import (BOOK_BUDGET_CPU_HOURS, FAIR_BUDGET_CPU_HOURS, GROUNDED_BUDGET_CPU_HOURS,
                   grid_cost, scoring_cost, training_cost)
from .grid import (ABLATION_ROW, ABLATION_SEEDS, ABLATIONS, FAIR_ROWS, GROUNDED_EVERY_SEED,
                   GROUNDED_LEFT_OUT, GROUNDED_LOOP, FairRow, datasets, fair_marl_grid, find_run,
                   grid, loop_grid, marl_grid, perception_grid)
from .runner import execute, run_command, run_grid
from .run_specs import FRAMES, DatasetSpec, LoopRun, MarlRun, PerceptionRun
from .storage import default_results_dir, default_work_dir, ensure_dataset, read_result
from .tables import load_results, loop_table, marl_table, perception_table

__all__ = ["ABLATION_ROW", "ABLATION_SEEDS", "ABLATIONS", "BOOK_BUDGET_CPU_HOURS",
           "FAIR_BUDGET_CPU_HOURS", "FAIR_ROWS", "FairRow", "fair_marl_grid", "FRAMES",
           "GROUNDED_BUDGET_CPU_HOURS", "GROUNDED_EVERY_SEED", "GROUNDED_LEFT_OUT",
           "GROUNDED_LOOP",
           "DatasetSpec", "LoopRun", "loop_grid", "loop_table",
           "MarlRun", "PerceptionRun", "datasets", "find_run", "grid", "grid_cost",
           "scoring_cost", "training_cost", "marl_grid", "perception_grid", "default_results_dir",
           "default_work_dir", "ensure_dataset", "execute", "read_result", "run_command",
           "run_grid", "load_results", "marl_table", "perception_table"]
