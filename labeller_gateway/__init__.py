"""Labels from people and from synthetic labellers.

Two words, two things (the CLI's and the docs' use):

- A **labeller** is a source of labels on the bus and the id the selector keeps, weights and deduplicates
  them by (``LabelAnswer.labeller_id``, ``labels/answer/<labeller>``, ``fewhug selector weight LABELLER``):
  a bus labeller process (``fewhug labeller``, ``bus_labeller.LabellerNode``), or an annotator of a gateway,
  whose answers the gateway publishes under the annotator's id. A synthetic labeller's *profile*
  (``--labeller noisy``, ``synthetic.SyntheticLabeller``) is the answer model every synthetic one uses.
- An **annotator** is someone answering at the label gateway's web page (``app``, ``store``): a person, or a
  synthetic stand-in using the HTTP API as a browser does (``fewhug annotate``, ``http_annotator``). The
  gateway's sessions, leases, rate limits, quality stats and database columns (``annotator_id``) are an
  annotator's; the id becomes the labeller id when the answer goes on the bus (``service.run_outbox``).
  The HTTP fields and the database columns keep the name ``annotator_id``: clients and stored databases
  depend on it.
"""
