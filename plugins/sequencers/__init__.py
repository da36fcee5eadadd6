"""Built-in tasai plugins: sequencers."""
