"""Training: configs' shared defaults, mesh + FSDP sharding, optimizer, loss/metrics, the jitted
train step, the loop with checkpoints and resume, logging, multi-host start-up.

Modules: `config_defaults` (every setting, `tiny`/`7b` variants, missing-file errors), `mesh`,
`sharding`, `optimizer`, `loss`, `metrics`, `flops` (MFU), `train_step`, `trainer` (`train`),
`logging`, `distributed`, `random_batches` (section-3 batches for tests and benchmarks).
"""
