"""The host side of the online run: the loop (`run`), the replay buffers (`buffers`) and the
batches built from them (`batches`), which frames update (`schedule`) and the asynchronous
mode's worker thread (`asynchronous`)."""
