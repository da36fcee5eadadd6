"""Planning: choosing the next measurement - discovery and refinement policies' kernel (policy,
gp, mapping, discovery_grid), the vetted menu and audit rules (menu, audit), motion-aware
sequencing (tour, sequencing), scoring helpers and the LLM provider base (providers).
"""
