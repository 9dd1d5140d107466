"""Studies: a sweep config and every run that belongs to it, across launches and folders (``romni-study``)."""
