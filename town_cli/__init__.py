"""The composition root: the `town` command line, and the only package that imports every other one.

`schema` ← `town_core` ← `replay`; `verifier` ← `schema` (and `town_core` inside R1 only);
`town_fuzz` above `town_core` and `verifier`; `town_cli` above everything. Each subcommand is
registered as `"module:function"` strings (`town_cli.main.COMMANDS`) and imported only when it runs.
"""
