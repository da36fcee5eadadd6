"""Built-in tasai plugins: auditors."""
