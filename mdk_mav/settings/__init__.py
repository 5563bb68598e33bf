"""The config sections, one file per owning package (mdk_mav/config.py composes them into ``Config``)."""
