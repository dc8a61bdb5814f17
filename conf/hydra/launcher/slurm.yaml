# Slurm through submitit (pip install 'tmaze[slurm]'): `-m hydra/launcher=slurm ...`.
# Jobs on other nodes need a shared tracking store: use tracking=server (docs/tracking.md);
# the embedded SQLite file is only safe on one machine's local disk.
defaults:
  - submitit_slurm
  - _self_

timeout_min: 60
cpus_per_task: 1           # the stages are single-threaded; one core per job
tasks_per_node: 1
mem_gb: 4
nodes: 1
partition: null            # set to your cluster's partition
array_parallelism: 64      # jobs of the array running at once
setup:                     # run in the sbatch script before srun: pin BLAS like the local workers
  - export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1
