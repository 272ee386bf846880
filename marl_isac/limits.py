"""Run-size bounds shared by the CLI, sweep files, study files and the sweep engine (resource bounds; the
measurements behind them are in docs/limits.md). A module of plain constants, so that importing it loads nothing:
a sweep worker reads :data:`MAX_THREADS` before numpy or torch set their thread pools."""

#: Training episodes of one command, trial or study setting at most.
MAX_EPISODES = 100_000
#: Evaluation episodes of one command or trial at most (also a sweep's seed stride: seeds' episodes never overlap).
MAX_EVAL_EPISODES = 10_000
#: Independent seeds of one reproduction point or study at most.
MAX_SEEDS = 100
#: torch / OpenMP threads of one process at most (``--threads``, a sweep task's ``cpus``): libgomp fails to create
#: 20,000 threads and 100,000 crashed the process.
MAX_THREADS = 256
#: Copies of one ``VectorUavIsacEnv`` at most: on the development machine (2 shared cores) construction + reset of
#: ``paper`` take 3.4 + 3.2 s and 0.5 GiB at 2^14 copies, 14 + 9 s and 1.7 GiB at 2^16, 49 + 43 s and 6.7 GiB at 2^18
#: (a step 0.06 / 0.2 / 1.0 s); 2^20 took minutes and ~27 GiB.
MAX_VECTOR_ENVS = 2**16
#: Trials of one sweep file at most: loading checks every grid combination (~6 ms each on the development machine:
#: 2,000 trials in 11 s), the driver keeps one result per trial and the store one file per trial; a grid of 4e6
#: combinations started validating for hours.
MAX_SWEEP_TRIALS = 10_000
