"""Developer tools behind subcommands (the benchmark); imported only by the subcommand that runs them."""
