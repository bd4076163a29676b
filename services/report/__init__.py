"""`coaegis report`: paper-style PNG figures and a report.md from finished run directories."""
