"""The ablation experiment's named budgets (``research.experiment.Setting``): ``cpu`` (sized on a
2-core CPU), ``paper`` (the paper's sizes, for a GPU) and ``smoke`` (the test suite's)."""

from __future__ import annotations

from research.experiment import Setting

SETTINGS: dict[str, Setting] = {
    # Sized on this 2-core CPU (1 thread per process; time estimate in research/experiment.py).
    "cpu": Setting("cpu", 128, 96, 0.25, 4, steps=400, epochs=1000, lr=5e-4, lr_step_epochs=1000,
                     train_seeds=[0, 1], test_seeds=[100], train_frames=60, test_frames=30, seeds=[0, 1, 2],
                     warmup_steps=1000, compile_losses=True, pose_scale=0.01, flow_max_steps=3000,
                     flow_check_every=250, flow_target_ratio=0.5),
    # The paper's settings (320x256, width 1.0, batch 12, 20 + 20 epochs, lr 1e-4 x 0.1 after 10).
    "paper": Setting("paper", 320, 256, 1.0, 12, steps=None, epochs=20, lr=1e-4, lr_step_epochs=10,
                       train_seeds=[0, 1, 2, 3], test_seeds=[100, 101], train_frames=200, test_frames=100,
                       seeds=[0, 1, 2], checkpoint_every=500, num_workers=4, flow_check_every=1000,
                       flow_check_frames=21),
    # Test-suite size: seconds end to end.
    "smoke": Setting("smoke", 64, 64, 0.125, 2, steps=2, epochs=1000, lr=1e-4, lr_step_epochs=1000,
                       train_seeds=[0], test_seeds=[100], train_frames=6, test_frames=6, checkpoint_every=1,
                       warmup_steps=1, flow_max_steps=2, flow_check_every=1, flow_check_frames=3),
}
