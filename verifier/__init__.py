"""`verifier`: everything that reads traces, importing `schema` only (`town_core` inside R1 alone).

- `verifier.scan.check_file`: every property of the catalogue on one trace, in one streaming pass;
- `verifier.properties`: the catalogue (`CATALOGUE`, `BY_ID`) and the per-route checks;
- `verifier.spec`: the contract's formulas restated independently of `town_core`;
- `verifier.recompute`: R1 (`town verify --recompute`), which rebuilds the interface;
- `verifier.results`: per-file results, their table, JSON and JUnit;
- `verifier.cli`: `town verify` / `town-verify`;
- `verifier.db`, `verifier.db_cli`: the DuckDB audit database, `town db`, `town sql` (loading one file:
  `verifier.db_load`; format facts, errors and results: `verifier.db_types`; layout: `verifier.db_schema`);
- `verifier.stats`, `verifier.stats_cli`: Wilson, Fisher, McNemar, `town stats`;
- `verifier.audit_report`: `town report`.
"""
