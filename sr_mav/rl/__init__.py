"""The RL setpoint governor: SB3 SAC training, export of the actor, SB3-free inference."""
