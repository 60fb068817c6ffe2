# fast_dev_run: one training and one validation batch on the smoke data (selects conf/preset/<stage>/fdr.yaml)
