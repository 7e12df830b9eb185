"""`just eval`: the paper's experiments for kurl, kurl_nosrm, pid and kalman, in the world model and in the full
simulator over Zenoh, with results.json and the report (policy_export.report).

Protocols (protocols.py; the definitions of every metric are sim_bridge.metrics'):
  stability       3 motions × 4 disturbances, 400 steps: CLE in pixels (as the paper), pointing error in degrees (fair
                  across zoom levels: a pixel at 400x is 1/8 of the angle of one at 50x), lost frames, mean p.
  robustness      the paper's signal-loss protocol (random motion, kurl_msgs.config.PAPER_SIGNAL_LOSS): Ro,
                  inFoV/outFoV and the zoom when the loss began; plus harder variants that are OUR extension (a
                  60-step loss; a loss while the vehicle manoeuvres), because the paper's 20-step loss does not
                  separate the methods here.
  image quality   mean p per step: normal (stability random/none), inFoV and outFoV (the paper protocol's runs).
  training speed  reward against wall-clock time of PPO in the world model and in the full simulator's gymnasium
                  environment (sim_bridge.env.TrackingEnv, batched by sim_bridge.vec_env.SimulatorVecEnv), same
                  budget, run side by side (training_speed.py).

Backends:
  world_model  world_model_backend.py: policy_export.world_model.WorldModel, E episodes as one batch.
  full_sim     full_sim_backend.py: `python -m sim_bridge.hil`, the simulator (JSBSim, rendered-frame recognizer) and
               the firmware as separate processes over Zenoh, lockstep; `--hil-workers` hil runs at a time.

Pairing: for each protocol every method flies the same seeds (world model: one seed for the batch, and nothing the
world draws depends on the actions; full simulator: episode i has seed s + i), so Wilcoxon signed-rank tests pair
episodes by seed (stats.py). Every finished (backend, method, protocol) is cached with the specification it was run
with (jobs.py); results.py builds results.json, targets.py checks the targets, runner.py runs it all.
"""
