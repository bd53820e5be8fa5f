"""The one exception type that commands turn into a clean error message."""


class TransCampError(Exception):
    """A user-facing error: bad input, missing file, wrong argument.

    The message must name the file, line or argument at fault; the CLI prints it
    without a traceback and exits with status 2.
    """


def one_line(exc: BaseException, limit: int = 300) -> str:
    """A library's error as one short line, for a :class:`TransCampError` that quotes it.

    YAML errors become ``line L, column C: problem`` (their marks otherwise take 3-4 lines);
    other multi-line texts are joined and cut at ``limit`` characters.
    """
    mark, problem = getattr(exc, "problem_mark", None), getattr(exc, "problem", None)
    if mark is not None and problem:
        context = getattr(exc, "context", None)
        return f"line {mark.line + 1}, column {mark.column + 1}: {context + ': ' if context else ''}{problem}"
    text = " ".join(part.strip() for part in str(exc).splitlines() if part.strip()) or type(exc).__name__
    return text if len(text) <= limit else text[: limit - 3] + "..."
