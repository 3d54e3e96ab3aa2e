"""`town_fuzz`: property-based fuzzing of the interface (system under test plus oracle).

It sits above `town_core` (the system under test) and `verifier` (the oracle's catalogue). Only
`strategies` and `search` need hypothesis (the `fuzz` extra; the `dev` extra includes it):

- `town_fuzz.oracle`: what is checked on one input (`check_example`, `property_reasons`), no hypothesis;
- `town_fuzz.search`: the hypothesis-driven search and shrinking (`fuzz`, `FuzzResult`);
- `town_fuzz.reproducer`: a counterexample's trace and pytest reproducer (`write_reproducer`);
- `town_fuzz.strategies`: public hypothesis strategies (instructions, labels, poisoned memories);
- `town_fuzz.poison`: poisoned memory entries and their kinds;
- `town_fuzz.cli`: `town fuzz` (imports the search only when it runs).

Imports: cli -> oracle, reproducer, and search when it runs; search -> reproducer -> oracle;
search -> strategies -> poison. Nothing imports back.
"""
