"""The cooperative iteration (Algorithm 1 of the paper), fault handling, the
coordinator process and the live monitor (docs/design.md section 6)."""
