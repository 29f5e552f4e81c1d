"""adaptcert train (to be built; see the issues)."""
