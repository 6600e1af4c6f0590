"""Stage 3: metrics, baselines, closed-loop evaluation, report and benchmarks (DESIGN §6-§7)."""
