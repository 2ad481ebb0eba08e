"""The companion-computer process (``sr-mav companion``): SR supervisor and governor over MAVLink."""
