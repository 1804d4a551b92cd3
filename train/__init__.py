"""Training of the strategic policy: ``python -m train`` (brax SAC on :class:`jaxrace.env.RaceEnv`).

* :mod:`train.config` — the typed config, presets and the CLI generated from it.
* :mod:`train.run` — the driver (progress bar, metrics, checkpoints, resume, export).
* :mod:`train.plot` — the learning-curve figure.
* :mod:`train.bench` — env throughput with both MPCs in the loop.
"""
