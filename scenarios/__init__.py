"""The scenario runner, the link model, reports, and the bundled scenario files."""
