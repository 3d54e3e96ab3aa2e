"""Trace verification (town-verify): see the verifier issue. Importable placeholder; imports `schema` only."""
