"""Built-in tasai plugins: instruments."""
