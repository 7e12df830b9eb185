"""`just eval`: the paper's experiments for kurl, kurl_nosrm, kurl_plus, pid and kalman, in the world model and in the
full simulator over Zenoh, with results.json, seeds.json and the report (policy_export.report).

Protocols (protocols.py; the definitions of every metric are sim_bridge.metrics'):
  stability       3 motions × 4 disturbances, 400 steps: CLE in pixels (as the paper), pointing error in degrees (fair
                  across zoom levels: a pixel at 400x is 1/8 of the angle of one at 50x), lost frames, mean p.
  robustness      the paper's signal-loss protocol (random motion, kurl_msgs.config.PAPER_SIGNAL_LOSS): Ro,
                  inFoV/outFoV and the zoom when the loss began; plus harder variants that are OUR extension (a
                  60-step loss; a loss while the vehicle manoeuvres), because the paper's 20-step loss does not
                  separate the methods here.
  distractors     stability/random/none+3vehicles and loss/paper+3vehicles: three other vehicles like the target near
                  it, which the camera's tracker can lock onto (OUR extension; full simulator only, the world model
                  renders none).
  image quality   mean p per step: normal (stability random/none), inFoV and outFoV (the paper protocol's runs).
  training speed  reward against wall-clock time of PPO in the world model and in the full simulator's gymnasium
                  environment (sim_bridge.env.TrackingEnv, batched by sim_bridge.vec_env.SimulatorVecEnv), same
                  budget, run side by side (training_speed.py).

Backends:
  world_model  world_model_backend.py: policy_export.world_model.WorldModel, E episodes as one batch.
  full_sim     full_sim_backend.py: `python -m sim_bridge.hil`, the simulator (JSBSim, rendered-frame recognizer) and
               the firmware as separate processes over Zenoh, lockstep; `--hil-per-cpu` hil runs per CPU.

Beside the methods:
  limit      the truth-fed bound (protocols.LIMIT), every protocol and backend: the simulator alone with `--bound` in
             the full simulator, world_model_backend.BoundDriver in the world model. Reported as a bound, never
             compared as a method (results.py keeps it apart).
  seeds      every training seed's kurl and kurl_plus (models/seeds/seed<k>/, `just train --seeds K`) as methods
             "kurl_plus@seed<k>", and kurl_plus's ablations (models/ablations/<name>.onnx) as "ablation:<name>": every
             protocol in the world model, VARIANT_FULL_SIM_PROTOCOLS in the full simulator; seeds.json has the figures
             over seeds (seed_spread.py). A seed's file that is the committed policy's copy is flown once.
  KURL+      against Kalman-PID and the limit, per scenario, with its checks (plus_comparison.py, targets.py).

Where the jobs run: one sweep (policy_export.sweep) of both backends' jobs, the costliest first, on the local process
pool (default, `--workers` CPUs), a local Ray instance (`--ray`) or a Ray cluster (`--ray-address HOST:PORT`). Each
task carries the contents of the files it flies and returns its records, which are stored here, so every pool gives
the same records; `--episodes-per-task N` splits full-simulator jobs into runs of consecutive episodes to spread them
wider. The training-speed experiment always runs on this machine: it measures it.

Pairing: for each protocol every method flies the same seeds (world model: one seed for the batch, and nothing the
world draws depends on the actions; full simulator: episode i has seed s + i), so Wilcoxon signed-rank tests pair
episodes by seed (stats.py). Every finished (backend, method, protocol) is cached with the specification it was run
with (jobs.py); results.py builds results.json, targets.py checks the targets, runner.py runs it all.
"""
