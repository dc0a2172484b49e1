"""Learning agents: one module per algorithm and the modules they share.

Algorithms: `ppo` (Brax's PPO), `sac` (Brax's SAC), `ddpg` (DDPG and TD3, with noise or guided
exploration: `guided`, GPS's local controllers), `demo_dpg` (learning from one demonstration),
`paper` (the source paper's training setup). Shared: `base` (the
run settings every agent config has, and the builder of its `Trainer`), `loop` (the `Trainer`
contract and the host training loop), `parallel` (the device mesh over devices and
processes), `population` (many seeds of one agent in one `vmap`ped program), `networks`,
`replay` (the on-device ring buffer), `programs` (compiled programs kept as exported
StableHLO between processes, so a warm start does not trace them).

Import the modules, e.g. `from sea_jax.agents import ddpg`; nothing heavy is imported here.
"""
