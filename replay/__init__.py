"""Deterministic replay of episodes: see the replay issue. Importable placeholder."""
