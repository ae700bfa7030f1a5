"""Studies: evaluation, comparisons with the baseline controllers, reports, plots, thermalisation."""
