"""Built-in tasai plugins: readers of facility scan files."""
