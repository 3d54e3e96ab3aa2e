"""Frozen copies of the verifier's per-route checks, as they were before the checks were rewritten for speed.

`properties.py`, `grounded.py`, `spec.py` and `route_ids.py` here are the code of `verifier/` at the
commit the rewrite (issue 13, goal 2) started from, with only their imports of each other pointed
at this package. `tests/verifier/test_checks_equivalence.py` holds the live checks to them: the same
findings, in the same order, on every route it can make. When a check changes *on purpose*, change
its copy here in the same commit (and say why): this package is the old behaviour, not the contract.
"""
