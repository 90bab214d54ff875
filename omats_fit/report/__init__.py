"""The fit's report: the JSON file and its pictures (loss plot, photo | fit | residual)."""
