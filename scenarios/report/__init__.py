"""What a run did, from its messages alone: the trace, the summary and its figures, the plots."""
