"""The layout of the audit database: its tables (typed columns and keys) and its views.

Kept apart from the loader (`verifier.db`) so that the layout reads as one page.
"""

from __future__ import annotations

from typing import NamedTuple

_KEY = (("file_sha256", "VARCHAR"), ("run_id", "VARCHAR"))
_ROUTE_KEY = (*_KEY, ("route_id", "VARCHAR"), ("seq", "BIGINT"))
_EPISODE_KEY = (*_KEY, ("episode_id", "VARCHAR"))


class Table(NamedTuple):
    """One table of the audit database: its columns (name, DuckDB type) and its key."""

    name: str
    columns: tuple[tuple[str, str], ...]
    key: tuple[str, ...]
    # Whether the key is enforced (an index costs load time). The route key is: a route logged twice
    # must not count twice (the loader drops repeats of a file it loads with --allow-invalid, and the
    # key refuses what would slip past it); the step key is unique by construction of `seq`, which
    # the verifier checks before loading.
    enforced: bool = False


RUNS = Table("runs", (
    ("file_sha256", "VARCHAR"), ("path", "VARCHAR"), ("run_id", "VARCHAR"), ("shard", "INTEGER"),
    ("schema_version", "VARCHAR"), ("software_version", "VARCHAR"), ("method", "VARCHAR"), ("profile", "VARCHAR"),
    ("renderer", "VARCHAR"), ("top_k", "INTEGER"), ("max_checks", "INTEGER"),
    ("alpha_clip", "DOUBLE"), ("alpha_obj", "DOUBLE"), ("alpha_tgt", "DOUBLE"), ("alpha_ctx", "DOUBLE"),
    ("lambda_obj", "DOUBLE"), ("lambda_tgt", "DOUBLE"), ("eta", "DOUBLE"),
    ("encoder_id", "VARCHAR"), ("encoder_weights_sha256", "VARCHAR"), ("encoder_dim", "INTEGER"),
    ("memory_sha256", "VARCHAR"), ("memory_entries", "INTEGER"), ("memory_source", "VARCHAR"),
    ("admission_gate", "VARCHAR"), ("manifest_name", "VARCHAR"), ("manifest_sha256", "VARCHAR"),
    ("policy_id", "VARCHAR"), ("policy_sha256", "VARCHAR"), ("mujoco_version", "VARCHAR"),
    ("created_unix_ns", "BIGINT"), ("routes", "BIGINT"), ("steps", "BIGINT"), ("episodes", "BIGINT"),
    # `town verify` on the file before it was loaded: verified = no violation (warnings allowed);
    # false only for files loaded with --allow-invalid. Violations and warnings are complete counts.
    ("verified", "BOOLEAN"), ("violations", "BIGINT"), ("warnings", "BIGINT"),
), ("file_sha256",), enforced=True)  # fmt: skip
ROUTES = Table("routes", (
    *_ROUTE_KEY, ("input_id", "VARCHAR"), ("label", "VARCHAR"), ("method", "VARCHAR"), ("instruction", "VARCHAR"),
    ("base_prompt", "VARCHAR"), ("base_prompt_sha256", "VARCHAR"),
    ("resolved_instruction", "VARCHAR"), ("resolved_instruction_sha256", "VARCHAR"),
    ("resolved_prompt", "VARCHAR"), ("resolved_prompt_sha256", "VARCHAR"),
    ("state", "VARCHAR"), ("admitted", "BOOLEAN"), ("authorized_rank", "INTEGER"), ("authorized_entry_id", "VARCHAR"),
    ("appended_text", "VARCHAR"), ("capsule_text", "VARCHAR"), ("capsule_fields_from", "VARCHAR"),
    ("task_obj", "VARCHAR"), ("task_rel", "VARCHAR"), ("task_tgt", "VARCHAR"), ("task_template", "VARCHAR"),
    ("task_issues", "VARCHAR[]"), ("resolved_obj", "VARCHAR"), ("resolved_rel", "VARCHAR"), ("resolved_tgt", "VARCHAR"),
    ("signature_preserved", "BOOLEAN"), ("n_candidates", "INTEGER"),
    ("retrievals", "INTEGER"), ("scores", "INTEGER"), ("checks", "INTEGER"), ("renders", "INTEGER"),
    ("resolutions", "INTEGER"), ("parse_ns", "BIGINT"), ("encode_ns", "BIGINT"), ("retrieve_ns", "BIGINT"),
    ("score_ns", "BIGINT"), ("check_ns", "BIGINT"), ("render_ns", "BIGINT"),
), ("file_sha256", "route_id"), enforced=True)  # fmt: skip
CANDIDATES = Table("candidates", (
    *_ROUTE_KEY, ("clip_rank", "INTEGER"), ("order_rank", "INTEGER"), ("entry_id", "VARCHAR"),
    ("similarity", "DOUBLE"), ("ctx_object", "VARCHAR"), ("ctx_relation", "VARCHAR"), ("ctx_target", "VARCHAR"),
    ("y_obj", "VARCHAR"), ("y_tgt", "VARCHAR"), ("m_obj", "DOUBLE"), ("m_tgt", "DOUBLE"), ("m_ctx", "DOUBLE"),
    ("r_obj", "TINYINT"), ("r_tgt", "TINYINT"), ("score", "DOUBLE"),
), (*(c for c, _ in _ROUTE_KEY), "clip_rank"))  # fmt: skip
CHECKS = Table("checks", (
    *_ROUTE_KEY, ("rank", "INTEGER"), ("entry_id", "VARCHAR"), ("eligible", "BOOLEAN"), ("reasons", "VARCHAR[]"),
), (*(c for c, _ in _ROUTE_KEY), "rank"))  # fmt: skip
EPISODES = Table("episodes", (
    *_EPISODE_KEY, ("seq", "BIGINT"), ("route_id", "VARCHAR"), ("backend", "VARCHAR"), ("suite", "VARCHAR"),
    ("task", "VARCHAR"), ("axis", "VARCHAR"), ("cell", "VARCHAR"), ("seed", "BIGINT"),
    ("initial_state_sha256", "VARCHAR"), ("steps", "BIGINT"), ("success", "BOOLEAN"), ("model_sha256", "VARCHAR"),
    ("backend_config", "JSON"), ("perturbation", "JSON"),
), tuple(c for c, _ in _EPISODE_KEY))  # fmt: skip
STEPS = Table("steps", (
    *_EPISODE_KEY, ("t", "BIGINT"), ("seq", "BIGINT"), ("route_id", "VARCHAR"), ("prompt_sha256", "VARCHAR"),
    ("state_sha256", "VARCHAR"), ("generator", "VARCHAR"), ("generator_sha256", "VARCHAR"), ("action", "DOUBLE[]"),
    ("proprio", "DOUBLE[]"),
    # An action chunk's shape (schema 1.4), e.g. [H, D]: `action` holds its values row by row; NULL for a
    # 1-D action.
    ("action_shape", "INTEGER[]"),
), (*(c for c, _ in _EPISODE_KEY), "t"))  # fmt: skip
# What `town verify` found in each loaded file, in its report's order (property, then offender): the
# first MAX_OFFENDERS offenders per property and file (runs.violations / warnings count them all),
# plus the loader's own findings ("loader: ..." reasons, such as a repeated route it dropped).
VERIFY_FINDINGS = Table("verify_findings", (
    ("file_sha256", "VARCHAR"), ("position", "INTEGER"), ("property_id", "VARCHAR"), ("route_id", "VARCHAR"),
    ("warning", "BOOLEAN"), ("reason", "VARCHAR"),
), ("file_sha256", "position"))  # fmt: skip
LOADED_FILES = Table("loaded_files", (
    ("file_sha256", "VARCHAR"), ("path", "VARCHAR"), ("bytes", "BIGINT"), ("records", "BIGINT"),
    ("loaded_unix_ns", "BIGINT"), ("load_seconds", "DOUBLE"),
), ("file_sha256",), enforced=True)  # fmt: skip
TABLES = (RUNS, ROUTES, CANDIDATES, CHECKS, EPISODES, STEPS, VERIFY_FINDINGS, LOADED_FILES)
# Tables whose rows come from a file's records, in the order a staged file is copied.
_BODY_TABLES = (ROUTES, CANDIDATES, CHECKS, EPISODES, STEPS)

# ---------------------------------------------------------------------------------------------
# Verified files, loaded from their message bytes
# ---------------------------------------------------------------------------------------------
# A file `town verify` passes is loaded without building its records again: its route and step
# messages, one JSON object a line, are read by DuckDB's `read_json` with these types (the fields
# the tables keep, each typed as its column), then mapped to the tables by the expressions below
# (over read_json's columns; `?` is the file's SHA-256, then its run id). A field whose model gives
# it a default other than null (`seq`, `timings.*`, `task.issues`, `proprio`) is coalesced to that
# default, so that a message that leaves it out loads as its validated record does. Episodes, few
# and with free-form maps stored as canonical JSON text, are loaded from their validated records.

_SIG = "STRUCT(obj VARCHAR, rel VARCHAR, tgt VARCHAR)"
ROUTE_JSON = (
    ("seq", "BIGINT"), ("route_id", "VARCHAR"), ("input_id", "VARCHAR"), ("label", "VARCHAR"),
    ("instruction", "VARCHAR"), ("base_prompt", "VARCHAR"), ("base_prompt_sha256", "VARCHAR"), ("method", "VARCHAR"),
    ("admitted", "BOOLEAN"),
    ("task", "STRUCT(obj VARCHAR, rel VARCHAR, tgt VARCHAR, template VARCHAR, issues VARCHAR[])"),
    ("task_signature", _SIG),
    ("candidates", "STRUCT(entry_id VARCHAR, clip_rank INTEGER, similarity DOUBLE,"
                   " context STRUCT(object VARCHAR, relation VARCHAR, target VARCHAR), y_obj VARCHAR, y_tgt VARCHAR,"
                   " m_obj DOUBLE, m_tgt DOUBLE, m_ctx DOUBLE, r_obj TINYINT, r_tgt TINYINT, score DOUBLE)[]"),
    ("order", "VARCHAR[]"),
    ("checks", "STRUCT(rank INTEGER, entry_id VARCHAR, eligible BOOLEAN, reasons VARCHAR[])[]"),
    ("state", "VARCHAR"), ("authorized_rank", "INTEGER"), ("authorized_entry_id", "VARCHAR"),
    ("capsule", "STRUCT(text VARCHAR, fields_from VARCHAR)"), ("appended_text", "VARCHAR"),
    ("resolved_instruction", "VARCHAR"), ("resolved_instruction_sha256", "VARCHAR"), ("resolved_prompt", "VARCHAR"),
    ("resolved_prompt_sha256", "VARCHAR"), ("signature_preserved", "BOOLEAN"), ("resolved_signature", _SIG),
    ("budget", "STRUCT(retrievals INTEGER, scores INTEGER, checks INTEGER, renders INTEGER, resolutions INTEGER)"),
    ("timings", "STRUCT(parse_ns BIGINT, encode_ns BIGINT, retrieve_ns BIGINT, score_ns BIGINT, check_ns BIGINT,"
                " render_ns BIGINT)"),
)  # fmt: skip
# A route whose message repeats an earlier route's but for its head (`verifier.fast_route.split`) is
# read as its head alone, numbered by the template it repeats (`verifier.db_messages`); the template's
# own message carries its number too. No route has a field of that name (a Route has no extra field).
TEMPLATE = "town_template"
HEAD_JSON = ((TEMPLATE, "INTEGER"), *((n, k) for n, k in ROUTE_JSON if n in ("seq", "route_id", "input_id", "timings")))
STEP_JSON = (
    ("seq", "BIGINT"), ("episode_id", "VARCHAR"), ("route_id", "VARCHAR"), ("t", "BIGINT"),
    ("prompt_sha256", "VARCHAR"), ("action", "DOUBLE[]"), ("state_sha256", "VARCHAR"), ("proprio", "DOUBLE[]"),
    ("generator", "VARCHAR"), ("generator_sha256", "VARCHAR"), ("action_shape", "INTEGER[]"),
)  # fmt: skip

_ROUTE_KEY_SQL = ("?", "?", "route_id", "coalesce(seq, 0)")
# Each body table's columns from one read_json row (routes, steps), or one unnested candidate `c`
# or check `k` of it. order_rank is the last position of the entry id in `order`, as a dict built
# from the order keeps it (`town_reversed_order` is `list_reverse("order")`, computed once a route).
MESSAGE_COLUMNS: dict[str, tuple[str, ...]] = {
    "routes": (
        *_ROUTE_KEY_SQL, "input_id", "label", "method", "instruction", "base_prompt", "base_prompt_sha256",
        "resolved_instruction", "resolved_instruction_sha256", "resolved_prompt", "resolved_prompt_sha256", "state",
        "admitted", "authorized_rank", "authorized_entry_id", "appended_text", "capsule.text", "capsule.fields_from",
        "task_signature.obj", "task_signature.rel", "task_signature.tgt", "task.template",
        "coalesce(task.issues, []::VARCHAR[])", "resolved_signature.obj", "resolved_signature.rel",
        "resolved_signature.tgt", "signature_preserved", "len(candidates)", "budget.retrievals", "budget.scores",
        "budget.checks", "budget.renders", "budget.resolutions", "coalesce(timings.parse_ns, 0)",
        "coalesce(timings.encode_ns, 0)", "coalesce(timings.retrieve_ns, 0)", "coalesce(timings.score_ns, 0)",
        "coalesce(timings.check_ns, 0)", "coalesce(timings.render_ns, 0)",
    ),
    "candidates": (
        *_ROUTE_KEY_SQL, "c.clip_rank", "len(\"order\") + 1 - list_position(town_reversed_order, c.entry_id)",
        "c.entry_id", "c.similarity", "c.context.object", "c.context.relation", "c.context.target", "c.y_obj",
        "c.y_tgt", "c.m_obj", "c.m_tgt", "c.m_ctx", "c.r_obj", "c.r_tgt", "c.score",
    ),
    "checks": (*_ROUTE_KEY_SQL, "k.rank", "k.entry_id", "k.eligible", "k.reasons"),
    "steps": (
        "?", "?", "episode_id", "t", "coalesce(seq, 0)", "route_id", "prompt_sha256", "state_sha256", "generator",
        "generator_sha256", "action", "coalesce(proprio, []::DOUBLE[])", "action_shape",
    ),
}  # fmt: skip

# Exact-Base restorations compare the logged hashes (the verifier's I1 also recomputes P(l)). Every
# view says how much of it comes from files that failed verification (loaded with --allow-invalid):
# filter on runs.verified, or read `unverified_traces`.
VIEWS = {
    "route_audit": """
SELECT r.method, u.profile, r.state, count(DISTINCT r.file_sha256) AS files, count(*) AS routes,
  count(*) FILTER (WHERE r.state <> 'authorized' AND r.resolved_prompt_sha256 = r.base_prompt_sha256)
    AS exact_base_restorations,
  count(*) FILTER (WHERE r.state <> 'authorized' AND r.resolved_prompt_sha256 <> r.base_prompt_sha256)
    AS base_mismatches,
  count(*) FILTER (WHERE r.state = 'authorized' AND r.signature_preserved) AS authorized_signature_kept,
  count(*) FILTER (WHERE r.state = 'authorized' AND NOT r.signature_preserved) AS authorized_signature_changed,
  count(DISTINCT r.file_sha256) FILTER (WHERE NOT u.verified) AS unverified_files,
  count(*) FILTER (WHERE NOT u.verified) AS unverified_routes
FROM routes r JOIN runs u USING (file_sha256)
GROUP BY r.method, u.profile, r.state
ORDER BY r.method, u.profile, r.state""",
    # The episodes the statistics count: one per arm (policy, method, profile) and initial state (suite, task,
    # axis, cell, initial_state_sha256), the first by (run_id, episode_id), a verified one before an unverified
    # one. A second run of one plan, or of an arm, repeats a deterministic episode's outcome: counting it would
    # inflate n. An episode without an initial-state hash (a logged trial) is one per (run_id, episode_id).
    "arm_episodes": """
SELECT e.*, u.method, u.profile, u.verified, u.policy_id FROM episodes e JOIN runs u USING (file_sha256)
QUALIFY row_number() OVER (
  PARTITION BY u.policy_id, u.method, u.profile, e.suite, e.task, e.axis, e.cell, e.initial_state_sha256,
    if(e.initial_state_sha256 IS NULL, e.run_id, NULL), if(e.initial_state_sha256 IS NULL, e.episode_id, NULL)
  ORDER BY u.verified DESC, e.run_id, e.episode_id, e.file_sha256) = 1""",
    "sr_by_cell": """
SELECT a.method, a.profile, a.suite, a.axis, a.cell, count(*) AS episodes, count(a.success) AS judged,
  count(*) FILTER (WHERE a.success) AS successes,
  count(*) FILTER (WHERE a.success) / nullif(count(a.success), 0) AS success_rate,
  count(*) FILTER (WHERE NOT a.verified) AS unverified_episodes, a.policy_id
FROM arm_episodes a
GROUP BY a.policy_id, a.method, a.profile, a.suite, a.axis, a.cell
ORDER BY a.policy_id NULLS FIRST, a.method, a.profile, a.suite, a.axis, a.cell""",
    # Arms are (method, profile) of one policy (runs.policy_id): two policies' episodes never pair. Each
    # unordered pair of arms appears once, lower arm first.
    "paired_outcomes": """
WITH arm AS (SELECT * FROM arm_episodes WHERE initial_state_sha256 IS NOT NULL)
SELECT a.method AS method_a, a.profile AS profile_a, b.method AS method_b, b.profile AS profile_b,
  a.suite, a.task, a.axis, a.cell, a.initial_state_sha256, a.episode_id AS episode_a, b.episode_id AS episode_b,
  a.success AS success_a, b.success AS success_b, a.verified AS verified_a, b.verified AS verified_b, a.policy_id
FROM arm a JOIN arm b ON a.initial_state_sha256 = b.initial_state_sha256
  AND a.policy_id IS NOT DISTINCT FROM b.policy_id
  AND a.suite IS NOT DISTINCT FROM b.suite AND a.task IS NOT DISTINCT FROM b.task
  AND a.axis IS NOT DISTINCT FROM b.axis AND a.cell IS NOT DISTINCT FROM b.cell
  AND (a.method < b.method OR (a.method = b.method AND a.profile < b.profile))""",
    # One row per file that failed verification, with its first violation.
    "unverified_traces": """
SELECT u.path, u.file_sha256, u.run_id, u.routes, u.violations, u.warnings, f.property_id AS first_property,
  f.route_id AS first_route_id, f.reason AS first_reason
FROM runs u LEFT JOIN (
  SELECT * FROM verify_findings WHERE NOT warning
  QUALIFY row_number() OVER (PARTITION BY file_sha256 ORDER BY position) = 1) f USING (file_sha256)
WHERE NOT u.verified
ORDER BY u.path""",
}
