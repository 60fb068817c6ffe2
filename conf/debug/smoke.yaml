# tiny, fast, CPU: selects conf/preset/<stage>/smoke.yaml of the stage being run
