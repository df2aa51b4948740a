"""Tables and figures: our results beside the paper's."""
