"""shared.process.log_once: a key is logged the first time only, on the caller's logger, at its level,
the record naming the caller's line."""

import logging

from shared.process.log_once import log_once


def test_logs_a_key_once_and_names_the_caller(caplog):
    log = logging.getLogger("scenefix.test_log_once")
    seen: set = set()
    with caplog.at_level(logging.INFO, logger=log.name):
        first = log_once(log, seen, "a", logging.WARNING, "bad %s (%d)", "input", 1)
        again = log_once(log, seen, "a", logging.WARNING, "bad %s (%d)", "input", 2)
        other = log_once(log, seen, "b", logging.INFO, "other")
    assert (first, again, other) == (True, False, True)
    assert [(r.name, r.levelno, r.getMessage()) for r in caplog.records] == [
        (log.name, logging.WARNING, "bad input (1)"), (log.name, logging.INFO, "other")]
    assert {r.filename for r in caplog.records} == {"test_log_once.py"}
    assert seen == {"a", "b"}
