from tasai.cli import entry

entry()
