"""adaptcert reports: HTML certificate reports (reports.certificate), comparisons (reports.compare) and the paper's experiments (reports.paper)."""
