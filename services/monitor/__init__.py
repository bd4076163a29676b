"""`coaegis monitor`: live web dashboard and terminal view of a run; see docs/architecture.md, section Monitor."""
