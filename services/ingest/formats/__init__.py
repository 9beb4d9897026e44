"""Input formats of other sources (CSV text, …); ``columns`` is the column map shared by the live
CSV decoder and the offline CSV reader (:mod:`triax.readers.csvfile`)."""
