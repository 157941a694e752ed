"""The benchmark: the synthetic Open6DOR-style suite (``suite``), running tasks concurrently and
scoring them (``runner``; on a Ray cluster ``ray_pool``), the strict physical check (``physical``), the
report (``report``, ``open6dor_report``, ``plots``), two runs paired (``compare``, ``stats``) and the progress
line (``status_line``)."""
