"""orchestrate — sweeps of acfnet trainings on Ray Tune, tracked in MLflow. Never imported by acfnet."""
