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
