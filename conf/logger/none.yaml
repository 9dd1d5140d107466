# No logger (metrics still go to metrics.json and the console).
{}
