#!/bin/bash
# A platform study on a SLURM cluster: one process per GPU (or one per CPU node), joined by
# JAX's distributed runtime. `srun` starts the processes; `stewart-jax study --cluster` calls
# jax.distributed.initialize(), which reads SLURM's environment (coordinator, process count
# and rank, local GPUs). Every process computes its share of each round of chunks; process
# 0 gathers them and writes the chunk files, the summary and the figures.
#
#   sbatch examples/slurm_study.sh                # submit
#   sbatch examples/slurm_study.sh                # again after a time-out: it resumes
#
# The output directory must be on a filesystem that process 0 can write and that survives
# the job (a rerun with the same arguments continues from the chunk files there).
#SBATCH --job-name=hexapod-study
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=4
#SBATCH --gpus-per-task=1
#SBATCH --cpus-per-task=8
#SBATCH --time=04:00:00
#SBATCH --output=%x-%j.out
# For CPU nodes instead: --ntasks-per-node=1, --cpus-per-task=<all cores>, no --gpus-per-task.
set -euo pipefail

NOMINAL=${NOMINAL:-hexapod.json}
OUT=${OUT:-$SLURM_SUBMIT_DIR/hexapod-study}

srun stewart-jax study --cluster --nominal "$NOMINAL" --noise V \
    --configurations 8 14 24 --noise-scale 0.5 1 2 \
    --trials 1000000 --chunk 256 --output-dir "$OUT"
