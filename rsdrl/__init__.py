"""rsdrl: residual sensor-fusion SAC / DDPG in JAX (networks, agents, replay, training loop)."""
