-- sr_fc.lua: the flight-controller half of sr-mav's software rejuvenation (SR), onboard a stock ArduCopter.
--
-- It answers the SR checkpoint (MAV_CMD_USER_1) and rollback (MAV_CMD_USER_2) of sr-mav's companion with
-- the rules of `sr-mav sim` (docs/protocol.md, "Software rejuvenation"): the tag, strictly increasing cycle
-- ids, retries, the decision tick and its age on this autopilot's clock, armed + GUIDED, finite and bounded
-- setpoints. A checkpoint saves the trusted image (the target position and yaw) and opens the mission-control
-- (MC) window; the window is closed on this autopilot's clock by the applet itself (the protected timer), the
-- image restored, and any injected attack ended. A companion that falls silent gets the failsafe: back to the
-- last checkpointed target. Events go out as NAMED_VALUE_INT SR_EVENT / SR_MODE on every MAVLink channel.
--
-- What it cannot roll back (docs/autopilots.md): the EKF and the controllers' integrators, which Lua cannot
-- save or restore. Attacks (SRFC_ATTACK, off by default) exist only for experiments, each for exactly the MC
-- window. Parameters are SRFC_*; `sr-mav ardupilot-applet DIR` writes this file with a matching .parm.
--
-- Every field that arrives is checked before it is used, and every step runs under pcall: an error is
-- reported and counted, and the applet keeps running (a stopped applet would mean no rollback in flight).

local VERSION = "1.0.0"
local VERSION_CODE = 10000 -- major * 10000 + minor * 100 + patch, sent as NAMED_VALUE_INT SR_APPLET

-- the SR protocol (sr_mav/mavlink/protocol.py; tests/test_ardupilot_applet.py checks they agree)
local CMD_CHECKPOINT = 31010
local CMD_ROLLBACK = 31011
local SR_TAG = 21330
local MAX_CYCLE_ID = 16777216 -- 2^24
local MAX_TICK = 1073741824 -- 2^30: Lua integers are 32-bit here (124 days of 10-ms ticks)
local MAX_YAW_RAD = 2 * math.pi
local MAX_SETPOINT_RANGE_M = 1000.0
local EVENT = {checkpoint = 1, rollback = 2, restored = 3, protected_timer = 4, failsafe = 5,
               attack_start = 6, attack_end = 7}
local SR_MODE_CODE = {SC = 0, MC = 2, RB = 3}

-- MAVLink ids and values (common dialect)
local MSG_HEARTBEAT, MSG_COMMAND_INT, MSG_COMMAND_LONG, MSG_COMMAND_ACK = 0, 75, 76, 77
local MSG_SET_POSITION_TARGET_LOCAL_NED, MSG_TIMESYNC, MSG_NAMED_VALUE_INT = 84, 111, 252
local ACCEPTED, TEMPORARILY_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4
local SEV_CRITICAL, SEV_WARNING, SEV_INFO = 2, 4, 6
local GUIDED = 4
local MOTOR1_FUNCTION = 33 -- SERVOn_FUNCTION of Motor1; Motor2..4 follow

-- parameters: SRFC_* through ArduPilot's own parameter system (a GCS sees and sets them)
local PARAM_TABLE_KEY = 83 -- "S"
local PARAM_PREFIX = "SRFC_"
-- name, default, lowest, highest: a value outside [lowest, highest], or not a number, is read as the default
local PARAMS = {
  {"ENABLE", 1, 0, 1},          -- 0: SR off, the SR commands answered UNSUPPORTED as stock firmware answers them
  {"T_MC", 0.2, 0.01, 10},      -- s: the MC window
  {"T_RB", 0.01, 0, 1},         -- s: the rollback, outputs held
  {"CP_AGE", 0.5, 0, 10},       -- s: a checkpoint decided longer ago is refused
  {"CMP_TMO", 1.0, 0, 60},      -- s: companion silence before the failsafe (0: off)
  {"TICK_MS", 10, 1, 1000},     -- ms: the companion's tick (its decision tick is time_boot_ms // TICK_MS)
  {"CMP_SYS", 1, 1, 255},       -- the companion's MAVLink system id
  {"CMP_COMP", 191, 0, 255},    -- its component id (MAV_COMP_ID_ONBOARD_COMPUTER)
  {"ATTACK", 0, 0, 3},          -- 0 none, 1 hijack, 2 freeze, 3 spoof (experiments only)
  {"ATK_PWM", 50, 0, 1000},     -- us: hijack authority, added to motor 1's output for the window
  {"SPOOF_M", 5.0, 0, 100},     -- m: spoof offset, horizontal and across the step
  {"ATK_LEN", 0, 0, 60},        -- s: how long an attack lasts; 0: exactly the MC window (longer: it outlives
                                -- the rollback, the experiment without SR)
}
local ATTACK_NAMES = {"hijack", "freeze", "spoof"}

local P, SPEC = {}, {}

local function add_params()
  assert(param:add_table(PARAM_TABLE_KEY, PARAM_PREFIX, #PARAMS), "SRFC_ parameter table not created")
  for i, entry in ipairs(PARAMS) do
    assert(param:add_param(PARAM_TABLE_KEY, i, entry[1], entry[2]), "SRFC_" .. entry[1] .. " not created")
    P[entry[1]] = Parameter(PARAM_PREFIX .. entry[1])
    SPEC[entry[1]] = entry
  end
end

-- a parameter's value, or its default when it is not a number within its range
local function setting(name)
  local spec, value = SPEC[name], P[name]:get()
  if type(value) ~= "number" or value ~= value or value < spec[3] or value > spec[4] then
    return spec[2]
  end
  return value
end

local function now_ms()
  return millis():toint()
end

-- state: one SR state machine, as sr_mav/sr/fc_core.py keeps it
local S = {
  mode = "SC",
  last_cp = -1,           -- the last checkpointed cycle
  last_rb = -1,           -- the last rolled-back cycle
  retired = -1,           -- a cycle rolled back before its checkpoint came
  rollback_due = nil,     -- a rollback command that came before T_MC: carried out at T_MC
  cp_ms = 0,              -- when the MC window opened
  mc_ms = 200,            -- its length (T_MC when it opened)
  rb_ms = 0,              -- when the rollback began
  cp_age = 0,             -- ticks from the checkpoint's decision to the applet taking it
  image = nil,            -- the trusted image: {n, e, d, yaw_rad}
  sr_mission = false,     -- from the first accepted checkpoint until disarmed
  companion = nil,        -- {sysid, compid, chan} of the SR commands' sender
  last_companion_ms = nil,
  failsafe = false,
  attack = nil,           -- the attack of this MC window, while it runs
  attack_end_ms = 0,      -- when it ends (the window's end unless SRFC_ATK_LEN is longer)
  spoof_target = nil,
  errors = 0,
  last_error_ms = -100000,
  text_tokens = 10,
  text_refill_ms = 0,
  last_version_ms = -100000,
  channels = {[0] = true},
}

-- --- sending --------------------------------------------------------------------------------
-- every channel a message has come in on (at least channel 0): ArduCopter's send_chan takes any channel below
-- its count of links, but SITL aborts on one whose port is "none", so only channels known to be live are used
local function each_channel(msgid, payload)
  for chan in pairs(S.channels) do
    pcall(mavlink.send_chan, mavlink, chan, msgid, payload)
  end
end

-- STATUSTEXT, at most 10 at once and then one a second (a flood of bad commands cannot flood the link)
local function say(severity, text)
  local now = now_ms()
  if now - S.text_refill_ms >= 1000 then
    S.text_tokens = math.min(10, S.text_tokens + (now - S.text_refill_ms) // 1000)
    S.text_refill_ms = now
  end
  if S.text_tokens < 1 then
    return
  end
  S.text_tokens = S.text_tokens - 1
  gcs:send_text(severity, string.sub(text, 1, 50))
end

-- NAMED_VALUE_INT stamped `t_ms`: an event carries the moment it took effect, not when its frame was packed
-- (sending waits for the channel's lock, vehicle calls for the main loop's)
local function named_int(name, value, t_ms)
  each_channel(MSG_NAMED_VALUE_INT, string.pack("<i4i4c10", t_ms, value, name .. string.rep("\0", 10 - #name)))
end

local function event(kind, t_ms)
  named_int("SR_EVENT", EVENT[kind], t_ms)
end

local function set_mode(mode, t_ms)
  if S.mode ~= mode then
    S.mode = mode
    named_int("SR_MODE", SR_MODE_CODE[mode], t_ms)
  end
end

local function ack(chan, command, result, sysid, compid)
  local progress = math.max(0, math.min(255, S.cp_age))
  pcall(mavlink.send_chan, mavlink, chan, MSG_COMMAND_ACK,
        string.pack("<I2BBi4BB", command, result, progress, S.last_cp, sysid, compid))
end

-- --- the vehicle ----------------------------------------------------------------------------
local function in_guided()
  return arming:is_armed() and vehicle:get_mode() == GUIDED
end

local function fly_to(n, e, d, yaw_rad)
  local target = Vector3f()
  target:x(n)
  target:y(e)
  target:z(d)
  return vehicle:set_target_pos_NED(target, true, math.deg(yaw_rad), false, 0, false, false)
end

local function motor_channels()
  local chans, pwms = {}, {}
  for i = 1, 4 do
    local chan = SRV_Channels:find_channel(MOTOR1_FUNCTION + i - 1)
    local pwm = SRV_Channels:get_output_pwm(MOTOR1_FUNCTION + i - 1)
    if chan == nil or pwm == nil then
      return nil
    end
    chans[i], pwms[i] = chan, pwm
  end
  return chans, pwms
end

-- every motor output held at `pwms` for `ms` milliseconds: the override ends by itself, in main-loop time
local function hold_outputs(chans, pwms, ms)
  for i = 1, 4 do
    SRV_Channels:set_output_pwm_chan_timeout(chans[i], math.floor(pwms[i]), ms)
  end
end

-- --- attacks (experiments): each for exactly the MC window ----------------------------------
-- the attack's end: a motor override has expired by itself at attack_end_ms (main-loop time); a spoofed target
-- lasts until the applet puts the trusted one back, at `t_ms`
local function end_attack(t_ms)
  if S.attack ~= nil then
    local ended_ms = S.spoof_target == nil and math.min(t_ms, S.attack_end_ms) or t_ms
    S.attack = nil
    S.spoof_target = nil
    event("attack_end", ended_ms)
  end
end

local function begin_attack(previous)
  end_attack(S.cp_ms) -- one that outlived its window ends with the next checkpoint
  local kind = math.floor(setting("ATTACK"))
  if kind == 0 then
    return
  end
  local length_ms = math.floor(setting("ATK_LEN") * 1000 + 0.5)
  S.attack_end_ms = S.cp_ms + (length_ms > 0 and length_ms or S.mc_ms)
  local window_ms = S.attack_end_ms - now_ms() -- the override ends by itself then, in main-loop time
  if window_ms < 1 then
    return
  end
  if kind == 1 or kind == 2 then
    local chans, pwms = motor_channels()
    if chans == nil then
      say(SEV_WARNING, "sr_fc: attack skipped: no motor outputs")
      return
    end
    if kind == 1 then -- hijack: motor 1 taken over, held at its output + authority; the others still fly
      local authority = setting("ATK_PWM")
      SRV_Channels:set_output_pwm_chan_timeout(chans[1], math.floor(math.min(2000, pwms[1] + authority)), window_ms)
    else -- freeze: every output held where it was
      hold_outputs(chans, pwms, window_ms)
    end
  else -- spoof: a target off the path, across the step, re-asserted until the rollback
    local img = S.image
    local dn, de = img[1] - previous[1], img[2] - previous[2]
    local len = math.sqrt(dn * dn + de * de)
    if len < 1e-3 then
      dn, de, len = 0, 1, 1
    end
    local off = setting("SPOOF_M")
    S.spoof_target = {img[1] + off * de / len, img[2] - off * dn / len, img[3], img[4]}
    fly_to(table.unpack(S.spoof_target))
  end
  S.attack = ATTACK_NAMES[kind]
  event("attack_start", S.cp_ms)
end

-- --- the SR cycle ---------------------------------------------------------------------------
-- RB: the trusted target back, the outputs held for T_RB (the attack's override has ended at T_MC by itself;
-- one that outlives the window, SRFC_ATK_LEN, goes on)
local function begin_rollback(kind)
  S.last_rb = S.last_cp
  S.rollback_due = nil
  local outlives = S.attack ~= nil and S.attack_end_ms > S.cp_ms + S.mc_ms
  local img = S.image
  if not (outlives and S.spoof_target ~= nil) then
    fly_to(img[1], img[2], img[3], img[4])
  end
  local chans, pwms = motor_channels()
  local hold_ms = math.floor(setting("T_RB") * 1000 + 0.5)
  if chans ~= nil and hold_ms > 0 and not outlives then
    hold_outputs(chans, pwms, hold_ms)
  end
  S.rb_ms = now_ms() -- the image is back: the MC window ends here
  if not outlives then
    end_attack(S.rb_ms)
  end
  set_mode("RB", S.rb_ms)
  event(kind, S.rb_ms)
  if kind == "protected_timer" then
    say(SEV_WARNING, "protected timer: cycle " .. S.last_cp)
  end
end

local function end_rollback(t_ms)
  set_mode("SC", t_ms)
  event("restored", t_ms)
end

-- a number in [lo, hi], truncated toward zero as a C cast; nil for NaN, inf or out of range
local function whole(value, lo, hi)
  if value ~= value or value < lo or value > hi then
    return nil
  end
  return math.tointeger(value >= 0 and math.floor(value) or math.ceil(value))
end

local function finite(value)
  return value == value and value ~= math.huge and value ~= -math.huge
end

-- param2, the cycle id; nil (and the refusal said) when it is not a whole number in 0..2^24
local function cycle_of(p, command)
  local cycle = whole(p[2], 0, MAX_CYCLE_ID)
  if cycle == nil then
    say(SEV_WARNING, "refused: cmd " .. command .. " cycle id " .. tostring(p[2]) .. ": not 0..2^24")
  end
  return cycle
end

local function checkpoint(p, now)
  local cycle = cycle_of(p, CMD_CHECKPOINT)
  if cycle == nil then
    return DENIED
  end
  local tick = whole(p[3], 0, MAX_TICK)
  if tick == nil then
    say(SEV_WARNING, "refused: cmd 31010 decision tick " .. tostring(p[3]) .. ": not 0..2^30")
    return DENIED
  end
  local yaw = finite(p[4]) and p[4] or 0.0
  if yaw < -MAX_YAW_RAD or yaw > MAX_YAW_RAD then
    say(SEV_WARNING, "refused: cmd 31010 param4 " .. tostring(yaw) .. ": beyond one turn")
    return DENIED
  end
  local n, e, d = p[5] + 0.0, p[6] + 0.0, p[7] + 0.0 -- floats: COMMAND_INT's int32 x, y would wrap when squared
  if not (finite(n) and finite(e) and finite(d)) then
    say(SEV_WARNING, "checkpoint refused: position not finite")
    return DENIED
  end
  if n * n + e * e + d * d > MAX_SETPOINT_RANGE_M * MAX_SETPOINT_RANGE_M then
    say(SEV_WARNING, "checkpoint refused: more than 1000 m from home")
    return DENIED
  end
  if cycle == S.last_cp then
    return ACCEPTED -- a retry of a command already carried out
  end
  if cycle < S.last_cp or cycle <= S.retired then
    say(SEV_WARNING, "refused: checkpoint " .. cycle .. " refused: stale cycle id (last " .. S.last_cp .. ")")
    return DENIED
  end
  if not in_guided() then
    say(SEV_WARNING, "refused: checkpoint refused: not armed in GUIDED")
    return DENIED
  end
  local tick_ms = math.floor(setting("TICK_MS"))
  local age = now // tick_ms - tick
  local max_age = math.floor(setting("CP_AGE") * 1000 / tick_ms + 0.5)
  if age < 0 or age > max_age then
    say(SEV_WARNING, "refused: checkpoint " .. cycle .. " refused: decided at tick " .. tick .. ", " .. age
        .. " ticks ago (at most " .. max_age .. ")")
    return DENIED
  end
  if S.mode ~= "SC" then
    say(SEV_WARNING, "refused: checkpoint refused during " .. S.mode)
    return TEMPORARILY_REJECTED
  end
  if not fly_to(n, e, d, yaw) then
    say(SEV_WARNING, "refused: checkpoint refused: target not taken")
    return FAILED
  end
  local previous = S.image or {n, e, d, yaw}
  S.image = {n, e, d, yaw}
  S.last_cp = cycle
  S.cp_age = age
  S.sr_mission = true
  S.cp_ms = now_ms() -- the new target is taken: the MC window starts here
  S.mc_ms = math.floor(setting("T_MC") * 1000 + 0.5)
  set_mode("MC", S.cp_ms)
  event("checkpoint", S.cp_ms)
  begin_attack(previous)
  return ACCEPTED
end

local function rollback(p, now)
  local cycle = cycle_of(p, CMD_ROLLBACK)
  if cycle == nil then
    return DENIED
  end
  if S.last_cp < 0 or cycle < S.last_cp then
    say(SEV_WARNING, "refused: rollback " .. cycle .. " refused: stale cycle id (last " .. S.last_cp .. ")")
    return DENIED
  end
  if cycle == S.last_rb or cycle == S.rollback_due or (cycle == S.last_cp and S.mode ~= "MC") then
    return ACCEPTED -- retried, or the protected timer got there first
  end
  if cycle ~= S.last_cp or S.mode ~= "MC" then
    if cycle == S.last_cp + 1 then
      S.retired = cycle -- its checkpoint never came: refused if it comes after all
    end
    say(SEV_WARNING, "refused: rollback " .. cycle .. " refused: no such checkpoint")
    return DENIED
  end
  if now - S.cp_ms < S.mc_ms then
    S.rollback_due = cycle -- early: the applet owns the window, T_MC it is
    return ACCEPTED
  end
  begin_rollback("rollback")
  return ACCEPTED
end

-- --- messages -------------------------------------------------------------------------------
local function our_sysid()
  local id = param:get("MAV_SYSID") or param:get("SYSID_THISMAV")
  return id or 1
end

local function from_companion(sysid, compid)
  return sysid == setting("CMP_SYS") and compid == setting("CMP_COMP")
end

-- one SR command (COMMAND_LONG or COMMAND_INT, already decoded into p[1..7])
local function handle_command(command, p, target_system, sysid, compid, chan)
  if command ~= CMD_CHECKPOINT and command ~= CMD_ROLLBACK then
    return
  end
  if target_system ~= 0 and target_system ~= our_sysid() then
    return -- for another vehicle: not ours to answer
  end
  local result
  if setting("ENABLE") < 0.5 or p[1] ~= SR_TAG then
    result = UNSUPPORTED -- another protocol on USER_1/2, or SR switched off
  elseif not from_companion(sysid, compid) then
    say(SEV_WARNING, "policy: SR command from " .. sysid .. "/" .. compid .. " refused")
    result = DENIED
  elseif command == CMD_CHECKPOINT then
    result = checkpoint(p, now_ms())
  else
    result = rollback(p, now_ms())
  end
  ack(chan, command, result, sysid, compid)
end

-- a received mavlink_message_t (the C struct mavlink:receive_chan gives): checksum, magic, len, incompat and
-- compat flags, seq, sysid, compid, the 24-bit msgid, then the payload
local HEADER_SIZE = 12

-- the payload cut to its length and padded with zeros to `size` (MAVLink 2 drops trailing zeros on the wire)
local function payload_of(msg, size)
  local body = string.sub(msg, HEADER_SIZE + 1, HEADER_SIZE + math.min(string.byte(msg, 4), size))
  return body .. string.rep("\0", size - #body)
end

local function handle(msg, chan)
  if type(msg) ~= "string" or #msg < HEADER_SIZE then
    return
  end
  if math.type(chan) == "integer" and chan >= 0 and chan < 16 then
    S.channels[chan] = true
  end
  local sysid, compid = string.byte(msg, 8), string.byte(msg, 9)
  local msgid = string.unpack("<I3", msg, 10)
  if from_companion(sysid, compid) then
    S.last_companion_ms = now_ms()
    if S.failsafe then
      S.failsafe = false
      say(SEV_INFO, "failsafe cleared: companion back")
    end
  end
  if msgid == MSG_COMMAND_LONG then
    local body = payload_of(msg, 33)
    local p = {string.unpack("<fffffff", body)}
    local command, target_system = string.unpack("<I2B", body, 29)
    handle_command(command, p, target_system, sysid, compid, chan)
  elseif msgid == MSG_COMMAND_INT then
    local body = payload_of(msg, 35)
    local p1, p2, p3, p4, x, y, z = string.unpack("<ffffi4i4f", body)
    local command, target_system = string.unpack("<I2B", body, 29)
    handle_command(command, {p1, p2, p3, p4, x, y, z}, target_system, sysid, compid, chan)
  end
end

-- --- time -----------------------------------------------------------------------------------
local function timers(now)
  if S.mode == "MC" and now - S.cp_ms >= S.mc_ms then
    begin_rollback(S.rollback_due == S.last_cp and "rollback" or "protected_timer")
  elseif S.mode == "RB" and now - S.rb_ms >= math.floor(setting("T_RB") * 1000 + 0.5) then
    end_rollback(now)
  end
  if S.attack ~= nil and now >= S.attack_end_ms then
    if S.spoof_target ~= nil then
      local img = S.image
      fly_to(img[1], img[2], img[3], img[4])
    end
    end_attack(now) -- an attack that outlived its window (SRFC_ATK_LEN)
  elseif S.spoof_target ~= nil then
    fly_to(table.unpack(S.spoof_target))
  end
  if not arming:is_armed() then
    S.sr_mission = false
  end
  local timeout_ms = setting("CMP_TMO") * 1000
  if S.sr_mission and not S.failsafe and timeout_ms > 0 and S.last_companion_ms ~= nil
      and now - S.last_companion_ms > timeout_ms and in_guided() then
    S.failsafe = true -- (out of GUIDED a pilot, a GCS or ArduCopter's own failsafe flies the vehicle)
    local img = S.image
    if S.mode == "SC" then
      fly_to(img[1], img[2], img[3], img[4])
    end
    event("failsafe", now)
    -- the silence as the applet measured it: its last message came at `now` minus this
    say(SEV_WARNING, "failsafe: companion silent " .. (now - S.last_companion_ms) .. " ms")
  end
  if now - S.last_version_ms >= 1000 then
    S.last_version_ms = now
    named_int("SR_APPLET", VERSION_CODE, now)
  end
end

-- the delay (ms) to the next run: the next SR deadline, at most 10 ms away
local function next_delay(now)
  local delay = 10
  if S.attack ~= nil then
    delay = math.min(delay, S.attack_end_ms - now)
  end
  if S.mode == "MC" then
    delay = math.min(delay, S.cp_ms + S.mc_ms - now)
  elseif S.mode == "RB" then
    delay = math.min(delay, S.rb_ms + math.floor(setting("T_RB") * 1000 + 0.5) - now)
  end
  return math.max(1, delay)
end

local function step()
  for _ = 1, 32 do -- the receive queue holds 25: one pass drains it
    local msg, chan = mavlink:receive_chan()
    if msg == nil then
      break
    end
    handle(msg, chan)
  end
  timers(now_ms())
end

local function update()
  local ok, err = pcall(step)
  if not ok then
    S.errors = S.errors + 1
    local now = now_ms()
    if now - S.last_error_ms >= 1000 then
      S.last_error_ms = now
      gcs:send_text(SEV_CRITICAL, string.sub("sr_fc error " .. S.errors .. ": " .. tostring(err), 1, 50))
    end
  end
  local okd, delay = pcall(next_delay, now_ms())
  return update, okd and delay or 10
end

local function init()
  add_params()
  mavlink:init(25, 6)
  for _, id in ipairs({MSG_COMMAND_LONG, MSG_COMMAND_INT, MSG_HEARTBEAT, MSG_SET_POSITION_TARGET_LOCAL_NED,
                       MSG_TIMESYNC}) do
    mavlink:register_rx_msgid(id)
  end
  mavlink:block_command(CMD_CHECKPOINT)
  mavlink:block_command(CMD_ROLLBACK)
  gcs:send_text(SEV_INFO, "sr_fc " .. VERSION .. ": SR ready, T_MC " .. math.floor(setting("T_MC")
                * 1000 + 0.5) .. " ms")
  return update, 10
end

return init()
