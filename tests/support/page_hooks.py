"""Every selector the browser tests use, in one map: the pages' ``data-*`` hooks.

The same attributes are what the pages' JavaScript looks elements up by, so a renamed hook
breaks here and there together.
"""

S = {
    # shared
    "body": "body[data-page]",
    "logout": "[data-logout]",
    "error": "[data-error]",
    "error_message": "[data-error-message]",
    "page_error": "[data-page-error]",
    # login
    "login_form": "[data-login-form]",
    "login_user": "[data-login-form] input[name=username]",
    "login_password": "[data-login-form] input[name=password]",
    "login_submit": "[data-login-submit]",
    # home
    "task_record": "[data-task=record]",
    "task_sketch": "[data-task=sketch]",
    # recorder
    "recorder": "wasd-recorder",
    "recorder_view": "[data-recorder-view]",
    "recorder_prompt": "[data-recorder-prompt]",
    "recorder_debug": "[data-recorder-debug]",
    "connection": "[data-connection]",
    "episode_number": "[data-episode-number]",
    "episodes_recorded": "[data-episodes-recorded]",
    "time_left": "[data-time-left]",
    # sketcher
    "sketcher": "reward-sketch",
    "sketch_area": "[data-sketch-area]",
    "sketch_video": "[data-sketch-video]",
    "sketch_submit": "[data-sketch-submit]",
    "sketch_undo": "[data-sketch-undo]",
    "sketch_clear": "[data-sketch-clear]",
    "sketch_empty": "[data-sketch-empty]",
    "sketch_submit_why": "[data-sketch-submit-why]",
    "sketch_timer": "[data-sketch-timer]",
    "outbox": "[data-outbox]",
    # welfare
    "welfare_today": "[data-welfare-today]",
    "today_demonstrations": "[data-today-demonstrations]",
    "break_reminder": "[data-break-reminder]",
    # jobs
    "launch_kind": "[data-launch-kind]",
    "launch_preset": "[data-launch-preset]",
    "launch_submit": "[data-launch-submit]",
    "launch_error": "[data-launch-error]",
    "launch_field": "[data-launch-fields] [data-field='{name}']",
    "job_monitor": "job-monitor",
    "job_progress": "[data-job-progress] [data-progress]",
    "job_curve": "[data-curve='{group}']",
    "job_cancel": "[data-job-cancel]",
    "job_logs": "[data-job-logs]",
    # tokens
    "token_name": "[data-token-name]",
    "token_create": "[data-token-create]",
    "token_secret": "[data-token-secret]",
    "token_row": "[data-token-row]",
    "token_revoke": "[data-token-revoke]",
    # dashboard
    "variant_row": "[data-variant-row='{variant}']",
    "video_grid_item": "[data-video-grid] figure",
    "heatmap": "[data-heatmap]",
    "contractor_row": "[data-contractor-row='{username}']",
    "cap_input": "[data-cap-input]",
}
