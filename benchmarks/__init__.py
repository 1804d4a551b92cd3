"""``python -m benchmarks`` (``make bench``): measured speed, fidelity, memory and reliability.

Every performance figure of docs/results.md comes from one command, as ratios measured side by side in one run
(the machines are shared and noisy; absolute times are informational only):

* :mod:`benchmarks.throughput` — env steps/s of the batched JAX env with both MPCs in the loop
  (:func:`train.bench.measure`) against the same duel stepped by the CasADi/IPOPT MPCs of ``eval`` in a
  Python loop (:func:`eval.closed_loop.run_duel`), on procedurally generated tracks.
* :mod:`benchmarks.solve_time` — the tuned exact ego MPC (:func:`eval.ocp.build_ocp`) on one fixed closed
  loop on Thunderhill West, and the same problems replayed through a straightforward ``Opti`` formulation
  with IPOPT (:mod:`benchmarks.opti_mpc`) and through FATROP.
* :mod:`benchmarks.fidelity` — the training MPC (:mod:`jaxrace.solvers`) against IPOPT on states sampled from
  Thunderhill closed loops, and a solo lap with each as the controller.
* :mod:`benchmarks.memory` — peak RSS of a short training run (:func:`train.run.run`) in a subprocess.
* :mod:`benchmarks.reliability` — the exact closed loop with a share of both cars' IPOPT solves failed on
  purpose (every failure must fall back and be counted, the ego stay on track), and a soak of the training
  env with random actions (nothing non-finite may leave it).

:mod:`benchmarks.report` writes ``summary.json`` and ``table.md`` atomically; :mod:`benchmarks.config` holds
the typed configuration and its modes (``full``, ``quick``, ``smoke``).
"""
