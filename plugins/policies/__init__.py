"""Built-in tasai plugins: policies."""
