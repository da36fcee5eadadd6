"""tasai built-in plugins (import package ``tasai_plugins``; sources in ``plugins/``)."""
