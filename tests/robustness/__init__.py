"""The bad-input corpus: every entry point fed damaged, absurd or hostile input (issue #8)."""
