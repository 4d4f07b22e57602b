"""The lowest layer of the library: checkpoints, atomic writes, progress lines, errors, seed
programs, data parallelism, resumable loops, background compiles, config value checks and
flat parameter vectors. It imports nothing of the project but `envs`."""
