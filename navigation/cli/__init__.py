"""Light command-line modules: options only; the implementation is imported when a command runs."""
