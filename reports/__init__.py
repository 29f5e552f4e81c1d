"""adaptcert reports (to be built; see the issues)."""
