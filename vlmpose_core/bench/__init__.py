"""The benchmark: the synthetic Open6DOR-style suite (``suite``), running tasks concurrently and
scoring them (``runner``), the strict physical check (``physical``) and the report (``report``)."""
