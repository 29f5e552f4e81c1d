"""adaptcert certify (to be built; see the issues)."""
