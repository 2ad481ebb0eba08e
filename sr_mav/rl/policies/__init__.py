"""Exported actors shipped with sr-mav (``sac_default.npz``: the default ``rl`` governor)."""
