"""Running the real command lines in-process, as a user would, and reading what they said."""


def run_main(main, argv, capsys) -> tuple[int, str, str]:
    """`main(argv)` of rimr or rimr-sim: (exit status, stdout, stderr)."""
    capsys.readouterr()
    try:
        main([str(a) for a in argv])
        code = 0
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    out = capsys.readouterr()
    return code, out.out, out.err
