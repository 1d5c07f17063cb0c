"""Fuzzing every reader (``ngif bench fuzz``): small valid seeds (``seeds``), format-aware
mutations (``mutate``), one target per reader (``targets``) and the watched, memory-limited run
that counts accepted inputs, clear errors, crashes and hangs (``harness``)."""
