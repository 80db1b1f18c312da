"""Package data for the demo: a short real CMU mocap clip (with its NOTICE)."""
