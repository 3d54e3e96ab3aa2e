"""The deterministic reference policy that stands in for a VLA fine-tuned on one instruction template."""
