"""`town_fuzz`: property-based fuzzing of the interface (system under test plus oracle).

It sits above `town_core` (the system under test) and `verifier` (the oracle's catalogue), and
needs hypothesis (the `fuzz` extra; the `dev` extra includes it):

- `town_fuzz.strategies`: public hypothesis strategies (instructions, labels, poisoned memories);
- `town_fuzz.poison`: poisoned memory entries and their kinds;
- `town_fuzz.search`: the oracle, the search and the reproducer writer (`fuzz`);
- `town_fuzz.cli`: `town fuzz`.
"""
