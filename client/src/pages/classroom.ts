// Classroom page: structure only in this phase (issue 7 adds rooms, presence and relayed audio + FAPs).
const roomStatus = document.getElementById('room-status');
const form = document.getElementById('join') as HTMLFormElement | null;
form?.addEventListener('submit', (ev) => {
  ev.preventDefault();
  if (roomStatus) roomStatus.textContent = 'Rooms are not available yet on this server.';
});
export {};
