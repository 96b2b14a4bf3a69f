"""Looking at things: figures, ``dbff show``, the range profile, the run report."""
