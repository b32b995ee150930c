"""The khe-stage library (subpackages by concern; see the README's layout table)."""
