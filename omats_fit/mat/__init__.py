"""The material: the OMATS2 model, the ``.mat`` format (parse and write), images named by OFML
name, and the analytic OMATS1 <-> OMATS2 mapping. Nothing here renders or fits."""
