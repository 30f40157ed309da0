"""Jobs: queue, runner threads, SQLite persistence and the handlers of each kind."""
