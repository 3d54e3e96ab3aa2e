"""I2 on the episodes of a `town serve` run: one upstream policy behind every episode of the run.

`town serve` writes, in each episode record's `backend_config`, the upstream it relayed to (`upstream`)
and the SHA-256 of the metadata frame that upstream sent on the episode's connection
(`upstream_metadata_sha256`). The proxy pins the metadata when it starts and refuses a connection
whose upstream sends other metadata, so every episode record of one run carries one hash: two hashes
in one file mean that two policies answered under the one policy the run header names. When the
header names the policy by the upstream itself (`policy_id` "openpi:" + the episode's `upstream`, as
`town serve` does without `--policy-id`), the hash is also the header's `parameter_sha256`.

Episode records without `upstream_metadata_sha256` (every other backend, `town_core.wrap`) are not
concerned. `verifier.scan` calls `UpstreamIdentity.findings` for each episode record of a file.
"""

from __future__ import annotations

from dataclasses import dataclass

from schema.records import Episode, RunHeader

METADATA_KEY, UPSTREAM_KEY = "upstream_metadata_sha256", "upstream"
# The policy id `town serve` gives an upstream named by its metadata: this prefix and the upstream's URL.
UPSTREAM_POLICY_PREFIX = "openpi:"


@dataclass
class UpstreamIdentity:
    """The upstream metadata hash of a file's first served episode, which every later one must share."""

    # (episode id, upstream_metadata_sha256) of the first episode record that has one.
    first: tuple[str, str] | None = None

    def findings(self, episode: Episode, header: RunHeader | None) -> list[str]:
        """I2 reasons about `episode`'s upstream identity (none for an episode that names no upstream metadata)."""
        digest = episode.backend_config.get(METADATA_KEY)
        if digest is None:
            return []
        reasons: list[str] = []
        text = str(digest)
        if self.first is None:
            self.first = (episode.episode_id, text)
        elif text != self.first[1]:
            reasons.append(f"episode {episode.episode_id}: upstream metadata SHA-256 {text[:12]}... differs from "
                           f"episode {self.first[0]}'s {self.first[1][:12]}...: another policy served it")  # fmt: skip
        policy = header.policy if header is not None else None
        upstream = episode.backend_config.get(UPSTREAM_KEY)
        named_by_upstream = policy is not None and policy.policy_id == f"{UPSTREAM_POLICY_PREFIX}{upstream}"
        if policy is not None and named_by_upstream and text != policy.parameter_sha256:
            reasons.append(f"episode {episode.episode_id}: upstream metadata SHA-256 {text[:12]}... is not the "
                           f"header's policy {policy.policy_id} ({policy.parameter_sha256[:12]}...)")  # fmt: skip
        return reasons
