"""Monte Carlo studies: above `calibration`.

- `paper_trials`: trials of the paper's procedure, over points and devices (`run_study`).
- `paper`: the paper's simulation study reproduced (`reproduce`, Table I, Figs. 4-6).
- `platform_trials`, `platform`: studies of `calibrate` on one's own platform
  (`stewart-jax study`).
- `distributed`: blocks of trials over devices, processes and hosts, resumable.
- `figures`: the studies' figures (matplotlib).
"""

from .paper import reproduce as reproduce
from .paper_trials import StudyPoint as StudyPoint
from .paper_trials import StudySettings as StudySettings
from .paper_trials import local_mesh as local_mesh
from .paper_trials import run_study as run_study
from .paper_trials import summarize as summarize
