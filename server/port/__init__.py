"""What crosses the loop's boundary: the commands (one type each), the ``LoopPort`` protocol and
its status snapshot, the events and the timing figures. Everything above depends on these."""
