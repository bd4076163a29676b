"""`coaegis sweep CASE`: the ground truth of a design space, a fixed-design run at every grid point."""
