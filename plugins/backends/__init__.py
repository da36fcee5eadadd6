"""Built-in tasai plugins: backends."""
