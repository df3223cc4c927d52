"""What a run leaves: the run folder and its tick log (:mod:`.runlog`), the loop's account of
the run (:mod:`.result`), the summary with the paper's metrics (:mod:`.summary`).
"""
