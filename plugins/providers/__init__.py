"""Built-in tasai plugins: providers."""
