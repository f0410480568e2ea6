"""Di-Long teacher/student trajectory forecaster: heatmaps, goal module, sampling, temporal module."""
