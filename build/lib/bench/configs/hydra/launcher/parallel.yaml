# Local jobs in parallel with Hydra's joblib launcher (loky processes), e.g.
#   python -m bench.train -m hydra/launcher=parallel threads=1 model=pointpillars_cpu,pillarbin_cpu seed=0,1,2
# Give each job threads=1 (or cores / n_jobs) so the jobs do not fight over the cores.
defaults:
  - joblib

n_jobs: 2
