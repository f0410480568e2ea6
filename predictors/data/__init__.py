"""Dataset readers -> `Scene` (tracks in metres) -> `Windows` (observed/future pairs for predictors)."""
